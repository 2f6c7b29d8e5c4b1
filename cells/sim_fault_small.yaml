# Small decaking cell for fault campaigns (cell campaign, bench/faults.py): cells/sim.yaml with 3 parts,
# a coarser powder update and a 3 s camera watchdog. bench/faults.py regenerates it from cells/sim.yaml.
# Decaking cell, simulated (thesis chapter 3): Denso VS060-like arm, 40 mm suction cup on an
# ATI Gamma-like wrist F/T sensor, Ensenso-like depth camera, brush station, passive flipping
# station, origin / destination / reject bins.
# World frame: Z up, origin on the table top below the robot base (drivers/types.py).
name: decaking-sim-fault-small
tick_hz: 50
clock: sim
seed: 1

world:
  physics_hz: 250          # 5 physics steps per 50 Hz tick (no remainder to carry)
  solver_iterations: 50
  arm:
    model: vs060
    base: {position: [0.0, 0.0, 0.0], rpy_deg: [0, 0, 0]}
    home_deg: [120, -10, 110, 0, 80, 0]   # parked over the destination side, clear of the camera's view of the bin
    tool:
      type: suction
      cup_diameter_mm: 50        # bellows cup sized for a 250 mm insole held while brushing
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
  # scene content (sim_drivers/scene.py, docs/scene.md); 10 caked insoles dropped as a pile
  scene:
    layout: decaking
    parts: {insole: 3}
    powder: {enabled: true, update_every: 10}
    # Laid out for the VS060's reach (~0.59 m from the base axis with the tool pointing down):
    # every pick, brush and place point within 0.52 m. The cell `stations:` below must match.
    stations:
      origin_bin:      {position: [0.36, -0.18, 0.0], inner_mm: [300, 280], wall_height_mm: 100}
      brush:           {position: [0.42, 0.16, 0.0], area_mm: [300, 200]}
      flipper:         {position: [-0.3031, 0.45, 0.0], rpy_deg: [0, 0, 180]}
      destination_bin: {position: [-0.35, 0.0, 0.0], inner_mm: [300, 300], wall_height_mm: 100}
      reject_bin:      {position: [0.0, -0.42, 0.0], inner_mm: [260, 220], wall_height_mm: 80}

stations:
  origin_bin:       {position: [0.36, -0.18, 0.0], size: [0.30, 0.28, 0.10]}
  brush:            {position: [0.42, 0.16, 0.06], size: [0.30, 0.20, 0.0]}
  flipper_entrance: {position: [-0.0953, 0.45, 0.52], rpy_deg: [180, 0, 180]}
  flipper_exit:     {position: [-0.0159, 0.45, 0.02], size: [0.30, 0.13, 0.05]}
  destination_bin:  {position: [-0.35, 0.0, 0.0], size: [0.30, 0.30, 0.10]}
  reject_bin:       {position: [0.0, -0.42, 0.0], size: [0.26, 0.22, 0.08]}
  home:             {position: [0.30, 0.00, 0.35], rpy_deg: [180, 0, 0]}
  park:             {position: [-0.02, -0.28, 0.35], rpy_deg: [180, 0, 0]}   # clear of the camera view of the bin and of the flipper

safety:
  workspace_min: [-0.35, -0.65, -0.02]
  workspace_max: [0.75, 0.65, 0.90]
  max_tcp_speed: 1.0
  max_contact_force: 150
  vacuum_loss: stop
  watchdog_s: {default: 60.0, camera: 3.0}   # a capture takes < 1 s: a hung camera is caught fast
  ft_free_motion_limit: 10.0   # suction tool: no trip in 206 fault-free runs (bench/faults.py)

devices:
  arm:    {driver: sim.arm}
  vacuum: {driver: sim.vacuum}
  ft:     {driver: sim.ft}
  camera: {driver: sim.camera, options: {position: [0.22, 0.08, 1.35], look_at: [0.22, 0.08, 0.0]}}
  io:     {driver: sim.io}
