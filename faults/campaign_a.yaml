# Compound scenario for campaigns (bench/faults.py): four faults one after the other in one run.
scenario: campaign_a
doc: "empty frame, seal loss at the first pick, F/T spike in a descent, protective stop at 10 s"
faults:
  - type: camera_empty_frame
    when: {on_call: camera.capture}
  - type: vacuum_seal_loss
    when: {on_start: pick}
    duration_s: 4.0
  - type: ft_spike
    when: {on_call: arm.guarded_move, nth: 2, delay_s: 0.15}
  - type: arm_protective_stop
    when: {at_s: 10.0}
