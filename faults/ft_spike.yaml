scenario: ft_spike
doc: "a 400 N spike for 50 ms, 0.15 s into the first guarded descent"
faults:
  - type: ft_spike
    when: {on_call: arm.guarded_move, delay_s: 0.15}
    params: {force_n: 400}
