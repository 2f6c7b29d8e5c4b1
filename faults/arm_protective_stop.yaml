scenario: arm_protective_stop
# planned transits go through execute_trajectory since the decaking moves were retimed (a run of
# 30 s made fewer than 3 move_linear calls and the fault never fired)
doc: "the arm latches a protective stop on its third planned transit"
faults:
  - type: arm_protective_stop
    when: {on_call: arm.execute_trajectory, nth: 3}
