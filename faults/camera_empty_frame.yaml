scenario: camera_empty_frame
doc: "the first capture has no depth"
faults:
  - type: camera_empty_frame
    when: {on_call: camera.capture}
