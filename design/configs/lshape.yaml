# Thesis 5.5.2 object 3: L-shaped part 116 x 60 x 36 mm with a zig-zag edge (generated).
parts:
  - name: lshape
    source: l_shape
    poses: {indices: [0, 2]}
sample: {length_mm: 20, width_mm: 20, thickness_mm: 5, penetration_mm: 4, stride_mm: 4}
gripper: {opening_mm: 50}
search: {max_pairs_per_pose: 3}
output: {dir: ../../out/fcso/lshape}
