# Decaking cell, simulated (thesis chapter 3): Denso VS060-like arm, 40 mm suction cup on an
# ATI Gamma-like wrist F/T sensor, Ensenso-like depth camera, brush station, passive flipping
# station, origin / destination / reject bins.
# World frame: Z up, origin on the table top below the robot base (drivers/types.py).
name: decaking-sim
tick_hz: 50
clock: sim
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
  # scene content (sim_drivers/scene.py, docs/scene.md): stations at their default layout
  # (origin bin (0.42, -0.22), brush (0.45, 0.12) tips at 60 mm, flipper drop (0.29, 0.42),
  # destination bin (-0.25, 0.40), reject bin (-0.05, -0.45)); 10 caked insoles dropped as a pile
  scene:
    layout: decaking
    parts: {insole: 10}
    powder: {enabled: true, update_every: 5}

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
  arm:    {driver: sim.arm}
  vacuum: {driver: sim.vacuum}
  ft:     {driver: sim.ft}
  io:     {driver: sim.io}
