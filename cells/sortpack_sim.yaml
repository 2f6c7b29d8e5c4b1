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
  # the gel grasps. Each part lies on the pick table around its nominal slot (`at`, with its
  # grasp frame there), moved by the run's seed up to `jitter_mm` in X and Y and turned up to
  # `jitter_deg` about the grasp frame's origin: the tree does not know these poses, the camera
  # estimates them. The yaw ranges follow what the camera can see (perception/sortpack_pose.py):
  # the cube's square footprint gives its yaw modulo 90 deg, so its pattern face stays within
  # +-30 deg of the feeding convention (pattern heading 0 deg, +x); the stairs' footprint and
  # steps give its whole yaw (+-45 deg here, so that it stays on the table clear of the cylinder);
  # the cylinder's yaw cannot be seen at all, so it lies at the convention +-3 deg (the thesis's
  # grasp yaw perturbation). The scene writes the label file (pattern -> part, placement, grasp
  # frame) where the tree's `labels` default reads it.
  # The stairs (46.2 x 20.3 mm, hole 48.5 x 22.3 mm) is longer than the gripper's 45 mm opening:
  # it is grasped across its 20.3 mm width, its pattern on a long side (-y), over the tall step
  # (15.4 mm off the centre, where the face is 30 mm high), and goes into its hole lengthwise.
  scene:
    layout: sortpack
    patterned:
      labels_file: runs/sortpack/labels.json
      parts:
        - {part: cube, pattern: 7, face: "-x", at: pick_1, jitter_mm: 10, jitter_deg: 30}
        - {part: cylinder, pattern: 311, face: "-x", at: pick_2, jitter_mm: 10, jitter_deg: 3}
        - {part: stairs, pattern: 862, face: "-y", offset_mm: 15.4, at: pick_3, jitter_mm: 10,
           jitter_deg: 45}

# Stations. A shadow box station is the centre of its hole at the box top (MoveToShadowBox): the
# scene's default sortpack row (sim_drivers/scene.py) puts the 90 x 90 x 45 mm boxes at
# x = -0.45, y = 0.10 / 0.21 / 0.32 on the table (z = 0). `pick_table` is the area the camera's
# estimate searches (EstimatePartPose: position = centre of its floor, size x, y, z; it ends
# 15 mm short of the first box). `pick_1..3` are the parts' nominal slots (the scene's `at`;
# SelectPick, for a tree without a camera, grasps there); `pick_area` is pick_1 (older trees and
# the bench's insertion rig).
stations:
  pick_1:       {position: [-0.45, -0.25, 0.0], rpy_deg: [180, 0, 0]}
  pick_2:       {position: [-0.45, -0.15, 0.0], rpy_deg: [180, 0, 0]}
  pick_3:       {position: [-0.45, -0.05, 0.0], rpy_deg: [180, 0, 90]}
  pick_area:    {position: [-0.45, -0.25, 0.0], rpy_deg: [180, 0, 0]}
  pick_table:   {position: [-0.45, -0.14, 0.0], size: [0.14, 0.36, 0.08]}
  box_cube:     {position: [-0.45, 0.10, 0.045], rpy_deg: [0, 0, 0]}
  box_cylinder: {position: [-0.45, 0.21, 0.045], rpy_deg: [0, 0, 0]}
  box_stairs:   {position: [-0.45, 0.32, 0.045], rpy_deg: [0, 0, 0]}
  shadow_box:   {position: [-0.45, 0.10, 0.045], rpy_deg: [0, 0, 0]}
  home:         {position: [-0.40, 0.00, 0.30], rpy_deg: [180, 0, 0]}
  # where the arm waits while the camera captures the pick table (EstimatePartPose's
  # clear_station): beside the boxes, out of every ray from the camera to the table; at its start
  # pose the wrist hides a 6 mm strip of the stairs' lowest step from the camera
  camera_clear: {position: [-0.25, 0.25, 0.30], rpy_deg: [180, 0, 0]}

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
  # depth camera over the pick table, looking straight down from 0.70 m (world +x at the image
  # top): the existing sim.camera, so its intrinsics are the Ensenso N35-like 640 x 512 set
  # (fx = fy = 754.7 px, 46.0 x 37.5 deg; 0.93 mm per pixel on the table) and its stereo noise
  # model (0.5 mm depth sigma at 0.7 m), not the thesis's L515 (1024 x 768, ~70 x 55 deg):
  # sim.camera takes no intrinsics option. The tree moves the arm to `camera_clear` before each
  # capture.
  camera:  {driver: sim.camera, options: {position: [-0.45, -0.15, 0.70], look_at: [-0.45, -0.15, 0.0],
                                          up: [1.0, 0.0, 0.0]}}
  io:      {driver: sim.io}
