scenario: estop
doc: "the operator presses the e-stop 3 s into the run for 0.5 s"
faults:
  - type: estop
    when: {at_s: 3.0}
    duration_s: 0.5
