scenario: camera_missing_parts
doc: "parts return no depth on the first capture (the bin looks empty)"
faults:
  - type: camera_missing_parts
    when: {on_call: camera.capture}
