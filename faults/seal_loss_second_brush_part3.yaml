# The issue's example: drop the vacuum seal during the second brushing of part 3.
scenario: seal_loss_second_brush_part3
doc: "drop the vacuum seal during the second brushing of part 3"
faults:
  - type: vacuum_seal_loss
    when: {on_start: brush_2/brush, part: 3, delay_s: 4.0}
    duration_s: 0.5
