# The cup leaks from the start of the first pick for 6 s: the seal cannot form at contact.
scenario: vacuum_seal_loss
doc: "vacuum seal loss during the first pick"
faults:
  - type: vacuum_seal_loss
    when: {on_start: pick}
    duration_s: 6.0
