scenario: campaign_c
doc: "relay stuck on, F/T bias drift, phantom part, e-stop at 10 s"
faults:
  - type: vacuum_relay_stuck_on
    when: {on_call: vacuum.set_vacuum, nth: 2}
    duration_s: 2.0
  - type: ft_bias_drift
    when: {on_call: ft.tare}
    duration_s: 4.0
    params: {rate_n_per_s: 5.0}
  - type: segmentation_false_positive
    when: {on_start: localize, nth: 3}
  - type: estop
    when: {at_s: 10.0}
    duration_s: 0.5
