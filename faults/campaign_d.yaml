scenario: campaign_d
doc: "empty frame, seal loss, a hung camera (watchdog), then the segmenter misses everything"
faults:
  - type: camera_empty_frame
    when: {on_call: camera.capture}
  - type: vacuum_seal_loss
    when: {on_start: pick, nth: 1}
    duration_s: 4.0
  - type: camera_missing_parts
    when: {on_call: camera.capture, nth: 4}
  - type: segmentation_false_negative
    when: {on_start: localize, nth: 6}
