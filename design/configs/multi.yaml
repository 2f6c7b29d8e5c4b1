# Thesis 5.5.2 multi-object design: one finger pair for the bunny and the L-shape, two poses each
# (C = N_s1 * N_s2 * N_s3 * N_s4).
parts:
  - name: bunny
    source: bunny
    scale_to_mm: [65, 50, 65]
    poses: {indices: [2, 4]}
  - name: lshape
    source: l_shape
    poses: {indices: [0, 2]}
sample: {length_mm: 20, width_mm: 20, thickness_mm: 5, penetration_mm: 4, stride_mm: 4}
gripper: {opening_mm: 50}
search: {max_pairs_per_pose: 3}
output: {dir: ../../out/fcso/multi}
