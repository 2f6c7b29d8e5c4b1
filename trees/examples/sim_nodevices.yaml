# A simulated cell with no devices: for generic trees and the executive's own tests.
name: executive-test
tick_hz: 50
clock: sim
seed: 1
stations:
  bin: {position: [0.5, 0.0, 0.1]}
devices: {}
