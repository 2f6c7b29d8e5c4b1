scenario: camera_depth_noise
doc: "heavy depth noise (15 mm) on the first capture"
faults:
  - type: camera_depth_noise
    when: {on_call: camera.capture}
    params: {sigma_m: 0.015}
