scenario: flipper_jam
doc: "the part jams in the flipping station for 8 s"
faults:
  - type: flipper_jam
    when: {on_start: flip}
    duration_s: 8.0
