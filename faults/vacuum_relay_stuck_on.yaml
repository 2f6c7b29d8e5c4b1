scenario: vacuum_relay_stuck_on
doc: "the vacuum relay does not open on the second set_vacuum call (the first release)"
faults:
  - type: vacuum_relay_stuck_on
    when: {on_call: vacuum.set_vacuum, nth: 2}
    duration_s: 3.0
