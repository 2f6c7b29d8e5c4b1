# Thesis 5.5.1: Stanford bunny (65 x 50 x 65 mm), Hand-E 50 mm, S = 20 x 20 x 5, D = 4, stride L/5,
# two stable poses.
parts:
  - name: bunny
    source: bunny
    scale_to_mm: [65, 50, 65]
    poses: {indices: [2, 4]}
sample: {length_mm: 20, width_mm: 20, thickness_mm: 5, penetration_mm: 4, stride_mm: 4}
gripper: {opening_mm: 50}
filter: {volume_ratio_threshold: 0.1, block_factor: 1.5}
search: {max_pairs_per_pose: 3}
output: {dir: ../../out/fcso/bunny}
