scenario: device_disconnect_vacuum
doc: "the vacuum I/O coupler drops off the network 2 s into the run"
faults:
  - type: device_disconnect
    device: vacuum
    when: {at_s: 2.0}
