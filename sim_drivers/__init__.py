"""The simulated cell: one pybullet world, simulated devices and protocol emulators."""
