scenario: ft_dropout
doc: "the F/T stream stops for 1 s, 0.1 s into the first guarded descent"
faults:
  - type: ft_dropout
    when: {on_call: arm.guarded_move, delay_s: 0.1}
    duration_s: 1.0
