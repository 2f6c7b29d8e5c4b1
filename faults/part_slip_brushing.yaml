scenario: part_slip_brushing
doc: "the part slips out of the cup 0.3 s into the first brushing path"
faults:
  - type: part_slip
    when: {on_call: arm.force_path, delay_s: 0.3}
