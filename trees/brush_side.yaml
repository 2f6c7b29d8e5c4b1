# One brushed side (thesis 3.4.2), included twice by decaking.yaml. If the part is lost from the
# cup while brushing, it lies on the bristles: find it there, pick it again and brush the side again.
tree: brush_side
params:
  side: {type: int, doc: "1 = first (under)side, 2 = the other side after flipping"}
  brush_time_s: {type: float, default: 20.0, doc: "brushing time for this side (s)"}
  normal_force_n: {type: float, default: 6.0, doc: "regulated brushing force (N)"}
  brush_speed: {type: float, default: 0.08, doc: "sliding speed along the cleaning path (m/s)"}
  transit_speed: {type: float, default: 1.0, doc: "linear TCP speed between stations (m/s)"}
  joint_speed: {type: float, default: 2.0, doc: "joint speed between stations (rad/s)"}
  segmenter: {type: str, default: maskrcnn, doc: "maskrcnn (the committed network, models/maskrcnn_default.pt) | classical (the depth-based segmenter)"}
  attempts: {type: int, default: 3, doc: "brushings of this side, counting the ones after a part lost on the brush was picked again"}
  max_held_offset_m: {type: float, default: 0.0, doc: "put a part held further than this from its centre of mass down on the brush, to be picked again nearer it (m; 0: never)"}
root:
  retry:
    name: brush_attempts
    attempts: "${attempts}"
    child:
      selector:
        name: brush_or_recover
        memory: true
        children:
          - timeout:
              seconds: 120
              child:
                Brush:
                  name: brush
                  side: "${side}"
                  time_limit: "${brush_time_s}"
                  normal_force: "${normal_force_n}"
                  brush_speed: "${brush_speed}"
                  transit_speed: "${transit_speed}"
                  joint_speed: "${joint_speed}"
                  max_held_offset: "${max_held_offset_m}"
          - sequence:
              name: recover_lost_part
              children:
                - CheckBlackboard: {name: was_lost, key: /lost, op: "true"}
                - Park: {name: clear_view_of_brush, station: park, transit_speed: "${transit_speed}",
                         joint_speed: "${joint_speed}"}
                - Localize: {name: find_lost_part, region: brush, wall_clearance: 0.0, segmenter: "${segmenter}", settle_time: 0.5,
                             wait_for_part: 2.0, depth_median_px: 3,
                             ports: {target: /lost_target, empty: /brush_empty, pickable: /brush_pickable}}
                - Pick: {name: repick, new_part: false, transit_speed: "${transit_speed}",
                         joint_speed: "${joint_speed}", ports: {target: /lost_target, part_tag: /lost_part}}
                # in the cup again: nothing is left on the brush (when this was the last attempt,
                # the part goes to the reject bin and nobody must be asked to clear the brush)
                - SetBlackboard: {name: found_again, key: /lost, value: false}
                # two pickable parts on the brush: a second insole came out of the pile with the
                # first (they interlock) and must not be brushed under it. The one in the cup goes
                # back into the origin bin (picked again later as a new part) and the other is
                # picked off the brush as a new part (which of the two is which, no sensor says)
                # A second part the first look did not count (under the first, or seen but not
                # pickable) shows once the first is in the cup: look again with the part held over
                # the origin bin, out of the brush's view (not from the park pose: there the held
                # part is too near the arm's own links for the planner to start from)
                - selector:
                    name: one_part_or_take_the_other
                    memory: true
                    children:
                      - sequence:
                          name: one_part_on_brush
                          children:
                            - CheckBlackboard: {name: one_pickable_part, key: /brush_pickable, op: "<=", value: 1}
                            - MoveTo: {name: clear_view_after_repick, station: origin_bin, height: 0.3}
                            - force_success:
                                child:
                                  Localize: {name: look_at_brush_again, region: brush, wall_clearance: 0.0, segmenter: "${segmenter}",
                                             settle_time: 0.3, depth_median_px: 3,
                                             ports: {target: /other_target, empty: /brush_empty}}
                            - CheckBlackboard: {name: brush_left_empty, key: /brush_empty, op: "true"}
                      - sequence:
                          name: put_back_and_take_the_other
                          children:
                            - Place: {name: back_to_origin_bin, station: origin_bin, final_state: in_bin,
                                      transit_speed: "${transit_speed}", joint_speed: "${joint_speed}"}
                            - SetBlackboard: {name: other_is_a_new_part, key: /lost_part, value: null}
                            - SetBlackboard: {name: other_on_brush, key: /lost, value: true}
                            - Park: {name: clear_view_of_the_other, station: park,
                                     transit_speed: "${transit_speed}", joint_speed: "${joint_speed}"}
                            - selector:
                                name: find_the_other_or_none
                                children:
                                  - Localize: {name: find_the_other, region: brush, wall_clearance: 0.0, segmenter: "${segmenter}",
                                               settle_time: 0.5, wait_for_part: 2.0, depth_median_px: 3,
                                               ports: {target: /lost_target, empty: /brush_empty}}
                                  # nothing there after all (one part seen as two): nothing to clear
                                  - sequence:
                                      name: no_other_part
                                      children:
                                        - CheckBlackboard: {name: brush_is_empty, key: /brush_empty, op: "true"}
                                        - SetBlackboard: {name: nothing_left_on_brush, key: /lost, value: false}
                                        - Fail: {name: no_second_part, reason: "no second part on the brush after all: the part put back is picked again as a new part"}
                            - Pick: {name: pick_the_other, new_part: false, transit_speed: "${transit_speed}",
                                     joint_speed: "${joint_speed}", ports: {target: /lost_target, part_tag: /lost_part}}
                            - SetBlackboard: {name: brush_cleared_of_both, key: /lost, value: false}
                - Fail: {name: brush_again, reason: "part re-picked from the brush: brushing this side again"}
