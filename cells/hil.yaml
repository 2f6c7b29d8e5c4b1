# Decaking cell, HARDWARE-IN-THE-LOOP: devices driven by their REAL adapter over the real wire
# protocol, on loopback, to a protocol emulator backed by the pybullet world below, which
# sim_drivers/emulators/realtime.py steps in real time (docs/drivers_arm.md). So far only the arm
# is wired (DensoArm over b-CAP -> BCAPEmulator -> sim.arm); the vacuum, F/T, camera and I/O need
# HIL adapters (real adapter + emulator on a real-time world), which are open (issue 5), so the
# decaking tree cannot run on this cell yet. World and stations are those of cells/sim.yaml.
name: decaking-hil
tick_hz: 50
clock: wall
seed: 1
world:
  physics_hz: 250
  solver_iterations: 50
  arm:
    model: vs060
    base:
      position:
      - 0.0
      - 0.0
      - 0.0
      rpy_deg:
      - 0
      - 0
      - 0
    home_deg:
    - 120
    - -10
    - 110
    - 0
    - 80
    - 0
    tool:
      type: suction
      cup_diameter_mm: 50
      tube_length_mm: 90
      bellows_stroke_mm: 12
      bellows_stiffness: 1500
      vacuum:
        supply_kpa: 20.0
        switch_threshold_kpa: 10.0
        normal_tolerance_deg: 20
        flatness_mm: 3.0
        attach_distance_mm: 6.0
        min_coverage: 0.92
  noise:
    ft_force_sigma: 0.06
    ft_torque_sigma: 0.003
    ft_bias_walk_force: 0.02
  scene:
    layout: decaking
    parts:
      insole: 10
    powder:
      enabled: true
      update_every: 5
      preston_k: 0.0056
    stations:
      origin_bin:
        position:
        - 0.36
        - -0.18
        - 0.0
        inner_mm:
        - 300
        - 280
        wall_height_mm: 100
      brush:
        position:
        - 0.42
        - 0.16
        - 0.0
        area_mm:
        - 300
        - 200
      flipper:
        position:
        - -0.3031
        - 0.36
        - 0.0
        rpy_deg:
        - 0
        - 0
        - 180
        lip_height_mm: 280
        wall_height_mm: 360
      destination_bin:
        position:
        - -0.28
        - -0.22
        - 0.0
        inner_mm:
        - 280
        - 280
        wall_height_mm: 100
      reject_bin:
        position:
        - 0.04
        - -0.42
        - 0.0
        inner_mm:
        - 220
        - 180
        wall_height_mm: 80
stations:
  origin_bin:
    position:
    - 0.36
    - -0.18
    - 0.0
    size:
    - 0.3
    - 0.28
    - 0.1
  brush:
    position:
    - 0.42
    - 0.16
    - 0.06
    size:
    - 0.3
    - 0.2
    - 0.05
  flipper_entrance:
    position:
    - -0.0953
    - 0.36
    - 0.51
    rpy_deg:
    - 180
    - 0
    - 180
  flipper_exit:
    position:
    - 0.062
    - 0.36
    - 0.02
    size:
    - 0.144
    - 0.13
    - 0.05
  destination_bin:
    position:
    - -0.28
    - -0.22
    - 0.0
    size:
    - 0.28
    - 0.28
    - 0.1
  reject_bin:
    position:
    - 0.04
    - -0.42
    - 0.0
    size:
    - 0.22
    - 0.18
    - 0.08
  home:
    position:
    - 0.3
    - 0.0
    - 0.35
    rpy_deg:
    - 180
    - 0
    - 0
  park:
    position:
    - -0.12
    - -0.05
    - 0.4
    rpy_deg:
    - 180
    - 0
    - 0
planning:
  enabled: true
safety:
  workspace_min:
  - -0.35
  - -0.65
  - -0.02
  workspace_max:
  - 0.75
  - 0.65
  - 1.0
  max_tcp_speed: 1.0
  max_contact_force: 150
  vacuum_loss: stop
devices:
  arm:
    driver: hil.denso
    options:
      timeout_s: 1.0
      slave_cycle_s: 0.008
      max_contact_force: 150
