# Sort and pack with a tactile gripper (thesis chapter 6, Fig 6.2, sec 6.3.4):
#   camera estimate of the next part's pose -> grasp (with the thesis's perturbation on top of the
#   estimate) -> tactile identify (IoU, eq 6.1) -> refine (ICP, Y_ref) -> move to that part's
#   shadow box -> compliant insertion (force guard, jam -> one retry with a search motion)
#   -> release.
# One part per cycle; the run stops once `parts` parts have been tried or the camera sees the
# pick area empty. The camera sees where a part lies and its shape (where to grasp it so that the
# gel meets its pattern: the label file's grasp frame), not which part it is: the tactile imprint
# says that, and so which box. A grasp whose imprint is not identified is retried once (regrasp:
# the arm goes out of the view and the camera estimates that part again, where the failed grasp
# left it); a part that cannot be inserted is lifted out and its cycle fails, the
# next cycle goes on with the next part. (SelectPick, the known pick stations of the cell, is
# still registered for trees without a camera.)
tree: sort_pack
params:
  parts: {type: int, default: 3, doc: "parts to pack (cycles); at most the pick stations listed"}
  library: {type: str, default: "", doc: "pattern library (library.json); empty: generate the thesis's 1095"}
  labels: {type: str, default: "runs/sortpack/labels.json",
           doc: "label file: pattern id -> part name, placement, grasp frame (the simulated scene writes it there)"}
  part_height: {type: float, default: 0.0302, doc: "part height at the grasp (m)"}
  perturb_xy_mm: {type: float, default: 2.5,
                  doc: "random grasp offset in X, Y on top of the camera estimate (thesis: 2.5 mm)"}
  perturb_yaw_deg: {type: float, default: 3.0, doc: "random grasp yaw on top of the estimate (thesis: 3 deg)"}
  pattern_heading_deg: {type: float, default: 0.0,
                        doc: "feeding convention: pattern faces of symmetric parts nearest this heading"}
  use_refinement: {type: bool, default: true, doc: "apply the tactile Y_ref (false: thesis baseline)"}
  insert_depth: {type: float, default: 0.015, doc: "insertion depth below the box top (m)"}
  jam_force_n: {type: float, default: 10.0, doc: "contact force that stops the descent (N)"}
blackboard:
  /label: null
  /picked: 0
  /pick_target: null
  /tried: []
  /area_empty: false
  /regrasp: false
root:
  selector:
    name: cycle
    children:
      - sequence:
          name: all_tried
          children:
            - CheckBlackboard: {name: parts_tried, key: /picked, op: ">=", value: "${parts}"}
            - StopRun: {name: done, reason: "all parts tried"}
      - sequence:
          name: area_empty
          children:
            - CheckBlackboard: {name: nothing_seen, key: /area_empty, op: "true"}
            - StopRun: {name: empty, reason: "pick area empty"}
      - sequence:
          name: pack_one
          children:
            # the depth camera's estimate, the arm out of its view: the next part's grasp frame
            # (base below the pattern, x = the pattern face's inward normal;
            # cells/sortpack_sim.yaml `pick_table`, `camera_clear`)
            - EstimatePartPose: {name: estimate, labels: "${labels}", clear_station: camera_clear,
                                 pattern_heading_deg: "${pattern_heading_deg}",
                                 ports: {index: /picked, tried: /tried, target: /pick_target,
                                         empty: /area_empty}}
            - SetBlackboard: {name: first_grasp_next, key: /regrasp, value: false}
            - retry:
                name: grasp_and_identify
                attempts: 2
                child:
                  sequence:
                    name: grasp_identify_refine
                    children:
                      # a regrasp estimates the part again first: the failed grasp may have
                      # turned or pushed it (the arm lifts and goes out of the camera's view)
                      - selector:
                          name: where_now
                          children:
                            - CheckBlackboard: {name: first_grasp, key: /regrasp, op: "false"}
                            - sequence:
                                name: re_estimate
                                children:
                                  - Release: {name: open_and_lift, retreat: 0.05}
                                  - EstimatePartPose: {name: estimate_again, labels: "${labels}",
                                                       pattern_heading_deg: "${pattern_heading_deg}",
                                                       count: false, follow: true, clear_station: camera_clear,
                                                       ports: {tried: /tried, target: /pick_target,
                                                               empty: /area_empty}}
                      - SetBlackboard: {name: regrasp_next, key: /regrasp, value: true}
                      - Release: {name: open_for_reference, retreat: 0.0}
                      - TactileReference: {name: tactile_reference}
                      - Grasp: {name: grasp, part_height: "${part_height}",
                                perturb_xy_mm: "${perturb_xy_mm}", perturb_yaw_deg: "${perturb_yaw_deg}",
                                ports: {target: /pick_target}}
                      - TactileIdentify: {name: identify, library: "${library}", labels: "${labels}",
                                          ports: {label: /label}}
                      - Refine: {name: refine, library: "${library}", labels: "${labels}"}
            - MoveToShadowBox: {name: to_shadow_box, use_refinement: "${use_refinement}",
                                boxes: {cube: box_cube, cylinder: box_cylinder, stairs: box_stairs},
                                ports: {label: /label}}
            - Insert: {name: insert, depth: "${insert_depth}", jam_force: "${jam_force_n}"}
            - Release: {name: release, announce: true, ports: {label: /label}}
