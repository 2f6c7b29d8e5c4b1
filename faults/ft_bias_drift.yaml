scenario: ft_bias_drift
doc: "the F/T zero drifts at 5 N/s from the first tare on"
faults:
  - type: ft_bias_drift
    when: {on_call: ft.tare}
    params: {rate_n_per_s: 5.0}
