scenario: arm_protective_stop
doc: "the arm latches a protective stop on its third linear move"
faults:
  - type: arm_protective_stop
    when: {on_call: arm.move_linear, nth: 3}
