scenario: campaign_e
doc: "F/T spike, relay stuck off, camera disconnect, then a hung camera"
faults:
  - type: ft_spike
    when: {on_call: arm.guarded_move, delay_s: 0.15}
  - type: vacuum_relay_stuck_off
    when: {on_call: vacuum.set_vacuum, nth: 3}
    duration_s: 2.0
  - type: device_hang
    device: camera
    when: {on_call: camera.capture, nth: 4}
