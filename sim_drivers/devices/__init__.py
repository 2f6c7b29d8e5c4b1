"""Simulated devices: each implements one `drivers.interfaces` interface on the shared SimWorld.

Registered in drivers/registry.py as sim.arm, sim.vacuum, sim.ft, sim.gripper, sim.io
(sim.camera: sim_drivers/devices/camera.py, sim.tactile: the tactile package).
"""
