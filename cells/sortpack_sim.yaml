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
  # (chapter 6 hole sizes), and the three parts of sec 6.3.4, each with a pattern of the thesis's
  # library (1095, seed 0: what the tree generates when its `library` is empty) cut into the face
  # the gel grasps, lying with its grasp frame at its pick station. The scene writes the label
  # file (pattern -> part, placement, grasp frame) where the tree's `labels` default reads it.
  # The stairs (46.2 x 20.3 mm, hole 48.5 x 22.3 mm) is longer than the gripper's 45 mm opening:
  # it is grasped across its 20.3 mm width, its pattern on a long side (-y), over the tall step
  # (15.4 mm off the centre, where the face is 30 mm high), and goes into its hole lengthwise.
  scene:
    layout: sortpack
    patterned:
      labels_file: runs/sortpack/labels.json
      parts:
        - {part: cube, pattern: 7, face: "-x", at: pick_1}
        - {part: cylinder, pattern: 311, face: "-x", at: pick_2}
        - {part: stairs, pattern: 862, face: "-y", offset_mm: 15.4, at: pick_3}

# Stations. A shadow box station is the centre of its hole at the box top (MoveToShadowBox): the
# scene's default sortpack row (sim_drivers/scene.py) puts the 90 x 90 x 45 mm boxes at
# x = -0.45, y = 0.10 / 0.21 / 0.32 on the table (z = 0). `pick_1..3` are the parts' estimated
# grasp frames (base below the pattern, x = the pattern face's inward normal; the tree picks them
# in this order); this cell has no camera: the scene puts the parts there and the tree's grasp
# perturbation is the estimate's error. `pick_area` is pick_1 (older trees and the bench).
stations:
  pick_1:       {position: [-0.45, -0.25, 0.0], rpy_deg: [180, 0, 0]}
  pick_2:       {position: [-0.45, -0.15, 0.0], rpy_deg: [180, 0, 0]}
  pick_3:       {position: [-0.45, -0.05, 0.0], rpy_deg: [180, 0, 90]}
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
