scenario: vacuum_relay_stuck_off
doc: "the vacuum relay does not close on the first set_vacuum call"
faults:
  - type: vacuum_relay_stuck_off
    when: {on_call: vacuum.set_vacuum}
    duration_s: 3.0
