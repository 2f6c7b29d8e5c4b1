# Sort-and-pack cell, simulated (thesis chapters 5-6): UR5e-like arm with a Robotiq Hand-E-like
# gripper (tactile GelSight Mini-like sensor in one finger), table with shadow boxes.
name: sortpack-sim
tick_hz: 50
clock: sim
seed: 1

world:
  physics_hz: 250
  arm:
    model: ur5e
    base: {position: [0.0, 0.0, 0.0], rpy_deg: [0, 0, 0]}
    tool:
      type: gripper
      stroke_mm: 50
      max_force: 185
      finger_friction: 1.0
  # scene content (sim_drivers/scene.py): table, shadow boxes for cube / cylinder / stairs
  # (chapter 6 hole sizes) at the shadow_box station, the three parts on the pick area
  scene:
    layout: sortpack
    parts: {cube: 1, cylinder: 1, stairs: 1}

# Stations. A shadow box station is the centre of its hole at the box top (MoveToShadowBox): the
# scene's default sortpack row (sim_drivers/scene.py) puts the 90 x 90 x 45 mm boxes at
# x = -0.45, y = 0.10 / 0.21 / 0.32 on the table (z = 0). `pick_area` is the cube's estimated base
# centre (no camera in this cell; the tree's grasp perturbation is the estimate's error).
stations:
  pick_area:    {position: [-0.45, -0.25, 0.0], rpy_deg: [180, 0, 0]}
  box_cube:     {position: [-0.45, 0.10, 0.045], rpy_deg: [0, 0, 0]}
  box_cylinder: {position: [-0.45, 0.21, 0.045], rpy_deg: [0, 0, 0]}
  box_stairs:   {position: [-0.45, 0.32, 0.045], rpy_deg: [0, 0, 0]}
  shadow_box:   {position: [-0.45, 0.10, 0.045], rpy_deg: [0, 0, 0]}
  home:         {position: [-0.40, 0.00, 0.30], rpy_deg: [180, 0, 0]}

safety:
  workspace_min: [-0.85, -0.85, -0.02]
  workspace_max: [0.85, 0.85, 1.00]
  max_tcp_speed: 1.0
  max_contact_force: 150

devices:
  arm:     {driver: sim.arm}
  gripper: {driver: sim.gripper}
  ft:      {driver: sim.ft}
  tactile: {driver: sim.tactile}
  io:      {driver: sim.io}
