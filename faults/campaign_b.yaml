scenario: campaign_b
doc: "depth noise, relay stuck off, F/T dropout in a descent, vacuum coupler disconnect at 10 s"
faults:
  - type: camera_depth_noise
    when: {on_call: camera.capture}
  - type: vacuum_relay_stuck_off
    when: {on_call: vacuum.set_vacuum}
    duration_s: 2.0
  - type: ft_dropout
    when: {on_call: arm.guarded_move, nth: 2, delay_s: 0.1}
    duration_s: 0.5
  - type: device_disconnect
    device: vacuum
    when: {at_s: 10.0}
