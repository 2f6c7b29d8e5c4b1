scenario: device_hang_camera
doc: "the camera accepts a capture and never delivers: the watchdog must safe-stop the cell"
faults:
  - type: device_hang
    device: camera
    when: {on_call: camera.capture}
