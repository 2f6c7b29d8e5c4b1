# HIL cells only (cells/hil.yaml): the arm's protocol emulator (RTDE / b-CAP) stops answering for 1 s
# 5 s into the run; the real adapter must report a timeout.
scenario: protocol_timeout_hil
doc: "the arm's protocol emulator goes silent for 1 s"
faults:
  - type: protocol_timeout
    device: arm
    when: {at_s: 5.0}
    duration_s: 1.0
