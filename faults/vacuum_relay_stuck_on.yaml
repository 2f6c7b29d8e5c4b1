scenario: vacuum_relay_stuck_on
doc: "the vacuum relay sticks closed as the part is carried to the flipper, so the release there does not happen"
faults:
  - type: vacuum_relay_stuck_on
    when: {on_start: flip}
    duration_s: 5.0
