"""Protocol emulators: servers on loopback that speak a device's real wire protocol, backed by the
simulated devices (any object implementing the driver interface), with protocol-level fault hooks
(`faults.FaultHooks`).

Arm emulators (this package): `ur_emulator.URControllerEmulator` (RTDE 30004, secondary interface
30002 for our URScript control program, dashboard 29999) and `bcap_emulator.BCAPEmulator` (Denso
b-CAP, 5007). `realtime.RealTimeDriver` advances the backing simulated world in real time for
hardware-in-the-loop runs; `kinematic_arm.KinematicArm` is a light Arm to back them in tests.
"""
