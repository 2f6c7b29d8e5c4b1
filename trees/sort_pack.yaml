# Sort and pack with a tactile gripper (thesis chapter 6, Fig 6.2):
#   reference frame -> grasp (with the thesis's perturbation) -> tactile identify (IoU, eq 6.1)
#   -> refine (ICP, Y_ref) -> move to the part's shadow box -> compliant insertion (force guard,
#   jam -> one retry with a search motion) -> release.
# One part per cycle, `parts` cycles. A grasp whose imprint is not identified is retried once
# (regrasp); a part that cannot be inserted is lifted out and the cycle fails.
tree: sort_pack
params:
  parts: {type: int, default: 3, doc: "parts to pack (cycles)"}
  library: {type: str, default: "", doc: "pattern library (library.json); empty: generate the thesis's 1095"}
  labels: {type: str, default: "", doc: "label file: pattern id -> part name and pattern placement"}
  pick_station: {type: str, default: pick_area, doc: "station of the part's estimated base pose"}
  part_height: {type: float, default: 0.0302, doc: "part height (m)"}
  perturb_xy_mm: {type: float, default: 2.5, doc: "random grasp offset in X, Y (thesis: 2.5 mm)"}
  perturb_yaw_deg: {type: float, default: 3.0, doc: "random grasp yaw (thesis: 3 deg)"}
  use_refinement: {type: bool, default: true, doc: "apply the tactile Y_ref (false: thesis baseline)"}
  insert_depth: {type: float, default: 0.015, doc: "insertion depth below the box top (m)"}
  jam_force_n: {type: float, default: 10.0, doc: "contact force that stops the descent (N)"}
blackboard:
  /label: null
root:
  repeat:
    name: pack_parts
    count: "${parts}"
    child:
      sequence:
        name: pack_one
        children:
          - retry:
              name: grasp_and_identify
              attempts: 2
              child:
                sequence:
                  name: grasp_identify_refine
                  children:
                    - Release: {name: open_for_reference, retreat: 0.0}
                    - TactileReference: {name: tactile_reference}
                    - Grasp: {name: grasp, station: "${pick_station}", part_height: "${part_height}",
                              perturb_xy_mm: "${perturb_xy_mm}", perturb_yaw_deg: "${perturb_yaw_deg}"}
                    - TactileIdentify: {name: identify, library: "${library}", labels: "${labels}",
                                        ports: {label: /label}}
                    - Refine: {name: refine, library: "${library}", labels: "${labels}"}
          - MoveToShadowBox: {name: to_shadow_box, use_refinement: "${use_refinement}",
                              boxes: {cube: box_cube, cylinder: box_cylinder, stairs: box_stairs},
                              ports: {label: /label}}
          - Insert: {name: insert, depth: "${insert_depth}", jam_force: "${jam_force_n}"}
          - Release: {name: release, ports: {label: /label}}
