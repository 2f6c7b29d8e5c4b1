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
    home_deg: [120, -10, 110, 0, 80, 0]   # parked over the flipper side, clear of the camera's view of the bin
    tool:
      type: suction
      cup_diameter_mm: 50        # bellows cup sized for a 250 mm insole held while brushing
      tube_length_mm: 90
      bellows_stroke_mm: 12
      bellows_stiffness: 1500     # N/m
      vacuum:
        supply_kpa: 20.0          # Karcher NT 70/2-like vacuum cleaner (~208 mbar)
        switch_threshold_kpa: 10.0
        normal_tolerance_deg: 20     # a 1.5-fold bellows cup conforms to ~20 deg of surface slope
        flatness_mm: 3.0             # bellows lip conforms over ~3 mm
        attach_distance_mm: 6.0      # lip rests ~2.2 mm off (contact margin) + up to 3 mm of curvature
        min_coverage: 0.92
  noise:
    ft_force_sigma: 0.06
    ft_torque_sigma: 0.003
    ft_bias_walk_force: 0.02
  # scene content (sim_drivers/scene.py, docs/scene.md); 10 caked insoles dropped as a pile
  scene:
    layout: decaking
    parts: {insole: 10}
    # Preston coefficient: the calibrated default (sim_drivers/powder.py PRESTON_K, README: powder
    # model; 20 s per side at 6 N, 0.08 m/s); the bristles touch the part as a Winkler bed under the
    # measured force (contact_model: bed)
    powder: {enabled: true, update_every: 5}
    # Laid out for the VS060's reach (~0.59 m from the base axis with the tool pointing down):
    # every pick, brush and place point within 0.52 m. The cell `stations:` below must match.
    stations:
      origin_bin:      {position: [0.36, -0.18, 0.0], inner_mm: [300, 280], wall_height_mm: 100}
      brush:           {position: [0.42, 0.16, 0.0], area_mm: [300, 200]}
      # 40 mm lower than the default station so the arm can come over it from above (flips 10/10
      # in bench/flip.py trials with these heights). The tray 100 mm longer than the default and
      # its mat smoother (0.3): a flipped part slides on to the end stop and rests clear of the
      # upper chute (98 of 100 drops whole part clear, against 0 of 40 with the 300 mm / 0.6 tray,
      # where its end stayed under the chute, out of the camera's sight, and the cup was put on
      # the visible end, 50-150 mm from its centre of mass)
      flipper:         {position: [-0.3031, 0.36, 0.0], rpy_deg: [0, 0, 180], lip_height_mm: 280, wall_height_mm: 360,
                        tray_length_mm: 400, tray_friction: 0.3}
      # destination beside the origin bin, at -85 deg of base rotation (session 13; it was at
      # -142 deg, where the reject bin is now): a stow swings 106 deg from the brush instead of
      # 163, the next pick 58 instead of 115 (`python bench/planning.py --set blend_stops=false`:
      # the planned stow 2.57 -> 2.00 s, the next pick 3.20 -> 2.41 s); behind the robot (beyond
      # the VS060's +-170 deg base range) a place needs an over-the-top swing, which the rare
      # reject can afford
      destination_bin: {position: [0.04, -0.42, 0.0], inner_mm: [280, 280], wall_height_mm: 100}
      reject_bin:      {position: [-0.28, -0.22, 0.0], inner_mm: [220, 180], wall_height_mm: 80}

stations:
  origin_bin:       {position: [0.36, -0.18, 0.0], size: [0.30, 0.28, 0.10]}
  brush:            {position: [0.42, 0.16, 0.06], size: [0.30, 0.20, 0.05]}   # tips at z 0.06
  flipper_entrance: {position: [-0.0953, 0.36, 0.51], rpy_deg: [180, 0, 180]}   # 30 mm above the station's drop point: clears the chute walls
  flipper_exit:     {position: [0.108, 0.36, 0.02], size: [0.265, 0.13, 0.05]}   # the open end of the tray up to its end stop: where a flipped part rests, clear of the upper chute
  # where the arm waits while a part slides through the flipper: high and on the robot's side of the
  # exit tray, reached by moving away from the chute (the planner does not know the sliding part),
  # and placed so that neither the cup nor the arm hides the tray from the camera
  flipper_wait:     {position: [0.108, 0.17, 0.33], rpy_deg: [180, 0, 0]}
  destination_bin:  {position: [0.04, -0.42, 0.0], size: [0.28, 0.28, 0.10]}
  reject_bin:       {position: [-0.28, -0.22, 0.0], size: [0.22, 0.18, 0.08]}
  home:             {position: [0.30, 0.00, 0.35], rpy_deg: [180, 0, 0]}
  park:             {position: [-0.12, -0.05, 0.40], rpy_deg: [180, 0, 0]}   # clear of the camera view of the bin and of the flipper

# collision-free moves between stations (planning/, docs/planning.md): RRT-Connect + time-optimal timing
planning:
  enabled: true
  # planned moves up to 0.97 m/s at the TCP: the cell's limit is 1 m/s (safety.max_tcp_speed), and the
  # timed trajectory is the executed one (the sim arm tracks it; the safety layer still refuses > 1 m/s)
  max_tcp_speed: 0.97
  # lift-over transits through 0.22 m first: the empty cup clears the bins' walls there, and the
  # move from the destination bin to the next pick took 2.74-2.82 s through 0.35 m, 2.42-2.50 s
  via_heights_m: [0.22, 0.28, 0.35, 0.5]

safety:
  workspace_min: [-0.35, -0.65, -0.02]
  workspace_max: [0.75, 0.65, 1.00]
  max_tcp_speed: 1.0
  max_contact_force: 150
  vacuum_loss: stop

devices:
  # guarded moves ramp at 1.5 m/s^2 (UR move-until-contact defaults to 1.2): the inertial force
  # of cup and part (about 1 N) stays below the 3-4 N contact thresholds
  arm:    {driver: sim.arm, options: {guard_accel: 1.5}}
  vacuum: {driver: sim.vacuum}
  ft:     {driver: sim.ft}
  camera: {driver: sim.camera, options: {position: [0.22, 0.08, 1.35], look_at: [0.22, 0.08, 0.0]}}
  io:     {driver: sim.io}
