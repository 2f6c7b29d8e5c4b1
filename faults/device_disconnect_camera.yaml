scenario: device_disconnect_camera
doc: "the camera drops off the network after its first capture"
faults:
  - type: device_disconnect
    device: camera
    when: {on_call: camera.capture, nth: 2}
