# Thesis 5.5.2 object 1: 30 mm cube with intricate internal geometry (generated), two poses.
parts:
  - name: cube
    source: intricate_cube
    poses: {indices: [0, 1]}
sample: {length_mm: 20, width_mm: 20, thickness_mm: 5, penetration_mm: 4, stride_mm: 4,
         closing_axes: [x]}
gripper: {opening_mm: 50}
search: {max_pairs_per_pose: 3}
output: {dir: ../../out/fcso/cube}
