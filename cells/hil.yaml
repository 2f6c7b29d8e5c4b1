# Every device is driven by its REAL adapter over its real wire protocol, talking on loopback to
# a protocol emulator backed by the pybullet world below; sim_drivers/emulators/realtime.py steps
# that world in real time (docs/drivers_arm.md). The arm: DensoArm over b-CAP -> BCAPEmulator ->
# sim.arm (VS060). Other devices are wired by their owners (docs/drivers_devices.md).
# Decaking cell, HARDWARE-IN-THE-LOOP (thesis chapter 3): Denso VS060-like arm, 40 mm suction cup on an
# ATI Gamma-like wrist F/T sensor, Ensenso-like depth camera, brush station, passive flipping
# station, origin / destination / reject bins.
# World frame: Z up, origin on the table top below the robot base (drivers/types.py).
name: decaking-hil
tick_hz: 50
clock: wall   # real adapters over TCP: the executive runs in real time
seed: 1

world:
  physics_hz: 250          # 5 physics steps per 50 Hz tick (no remainder to carry)
  solver_iterations: 50
  arm:
    model: vs060
    base: {position: [0.0, 0.0, 0.0], rpy_deg: [0, 0, 0]}
    home_deg: [0, -10, 110, 0, 80, 0]
    tool:
      type: suction
      cup_diameter_mm: 40
      tube_length_mm: 90
      bellows_stroke_mm: 12
      bellows_stiffness: 1500     # N/m
      vacuum:
        supply_kpa: 20.0          # Karcher NT 70/2-like vacuum cleaner (~208 mbar)
        switch_threshold_kpa: 10.0
        normal_tolerance_deg: 15
        flatness_mm: 2.0
        min_coverage: 0.92
  noise:
    ft_force_sigma: 0.06
    ft_torque_sigma: 0.003
    ft_bias_walk_force: 0.02

stations:
  origin_bin:   {position: [0.42, -0.22, 0.00], rpy_deg: [180, 0, 0]}
  brush:        {position: [0.45, 0.12, 0.06], rpy_deg: [180, 0, 0]}
  flip_entry:   {position: [0.20, 0.38, 0.22], rpy_deg: [180, 0, 0]}
  flip_exit:    {position: [0.30, 0.42, 0.02], rpy_deg: [180, 0, 0]}
  dest_bin:     {position: [-0.05, 0.45, 0.10], rpy_deg: [180, 0, 0]}
  reject_bin:   {position: [-0.05, -0.45, 0.10], rpy_deg: [180, 0, 0]}
  home:         {position: [0.30, 0.00, 0.35], rpy_deg: [180, 0, 0]}

safety:
  workspace_min: [-0.35, -0.65, -0.02]
  workspace_max: [0.75, 0.65, 0.90]
  max_tcp_speed: 1.0
  max_contact_force: 150
  vacuum_loss: stop

devices:
  arm:
    driver: hil.denso          # on the real cell: denso.bcap with host: <RC8 address>
    options:
      timeout_s: 1.0
      slave_cycle_s: 0.008
      max_contact_force: 150
