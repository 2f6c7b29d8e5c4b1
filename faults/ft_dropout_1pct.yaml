# "1 % of F/T frames are lost": each wrench() read has a 1 % chance to start a 0.2 s dropout.
scenario: ft_dropout_1pct
doc: "1 % of F/T reads start a short dropout"
faults:
  - type: ft_dropout
    when: {probability: 0.01, per: ft.wrench, max_count: 5}
    duration_s: 0.2
