# Decaking of powdered parts, thesis chapter 3 (Fig 3.4):
#   localize -> pick -> brush side 1 -> flip -> relocalize -> pick -> brush side 2 -> stow,
# one part per cycle, until the origin bin is empty. Unlike the thesis, the next part is localized
# while the current one is brushed on its second side (the camera sees the bin meanwhile).
# Recovery: re-localize and re-pick on a failed pick; a part lost while brushing is found on the
# brush and picked again (brush_side.yaml); a part that cannot be finished goes to the reject bin;
# after `max_failed_cycles` failed parts in a row the cell pauses for the operator (OperatorPause:
# `cell operator RUN_ID resume|abort`).
tree: decaking
params:
  brush_time_s: {type: float, default: 20.0, doc: "brushing time per side (s); the thesis used 20"}
  normal_force_n: {type: float, default: 6.0, doc: "regulated brushing force (N)"}
  brush_speed: {type: float, default: 0.08, doc: "sliding speed along the cleaning path (m/s)"}
  transit_speed: {type: float, default: 1.0, doc: "linear TCP speed between stations (m/s)"}
  joint_speed: {type: float, default: 2.0, doc: "joint speed between stations (rad/s)"}
  segmenter: {type: str, default: maskrcnn, doc: "maskrcnn (the committed network, models/maskrcnn_default.pt) | classical (the depth-based segmenter): the origin bin's pile and the brush"}
  tray_segmenter: {type: str, default: classical, doc: "the segmenter of the flipper's exit tray (one flipped part on a dark tray): classical (its area of interest is a sixth of the network's window: a faster capture, and a fraction of the network's CPU) | maskrcnn"}
  part_area_cm2: {type: float, default: 163.0, doc: "the area a whole part covers seen from above (cm2; the insole: 163, its mesh's projection); in the origin bin the classical segmenter cuts an instance above 0.6 x this in two where two planes explain it, and a part still seen larger than 1.15 x this is touching parts seen as one and is picked last (0: neither)"}
  pick_attempts: {type: int, default: 3, doc: "localize+pick attempts per part"}
  max_failed_cycles: {type: int, default: 3, doc: "failed parts in a row before the cell asks the operator"}
  operator_timeout_s: {type: float, default: 300.0, doc: "an unanswered operator pause aborts the run after this long (s)"}
  brush_attempts: {type: int, default: 3, doc: "brushings per side, counting the ones after a part lost on the brush was picked again (then it goes to the reject bin)"}
  max_held_offset_m: {type: float, default: 0.0, doc: "a part held further than this from its centre of mass is put down on the brush and picked again nearer it (m; 0, the default: never; 0.12 measured no better, docs/STATUS.md #4)"}
blackboard:
  /prelocalized: false
  /bin_empty: false
  /held: null
  /failed_cycles: 0
  /failed_picks: []
  /in_flipper: null
  /regripped: null
root:
  selector:
    name: cycle
    children:
      - sequence:
          name: decake_part
          children:
            - retry:
                name: pick_attempts
                attempts: "${pick_attempts}"
                child:
                  sequence:
                    name: localize_and_pick
                    children:
                      - selector:
                          name: get_target
                          children:
                            - sequence:
                                name: use_prelocalized
                                children:
                                  - CheckBlackboard: {name: have_prelocalized, key: /prelocalized, op: "true"}
                                  - SetBlackboard: {name: consume_prelocalized, key: /prelocalized, value: false}
                            - sequence:
                                name: look_at_bin
                                children:
                                  - Park: {name: clear_view, station: park, transit_speed: "${transit_speed}",
                                           joint_speed: "${joint_speed}"}
                                  - Localize: {name: localize, region: origin_bin, segmenter: "${segmenter}", part_area: "${part_area_cm2}",
                                               ports: {empty: /bin_empty, avoid: /failed_picks}}
                      - Pick: {name: pick, transit_speed: "${transit_speed}", joint_speed: "${joint_speed}"}
            - include:
                file: brush_side.yaml
                name: brush_1
                params: {side: 1, brush_time_s: "${brush_time_s}", normal_force_n: "${normal_force_n}",
                         max_held_offset_m: "${max_held_offset_m}", attempts: "${brush_attempts}",
                         brush_speed: "${brush_speed}", transit_speed: "${transit_speed}",
                         joint_speed: "${joint_speed}", segmenter: "${segmenter}"}
            - DropInFlipper: {name: flip, transit_speed: "${transit_speed}", joint_speed: "${joint_speed}"}
            - retry:
                name: repick_attempts
                attempts: 2
                child:
                  sequence:
                    name: relocalize_and_pick
                    children:
                      # while the part slides and flips, the arm comes over the exit tray (out of
                      # the camera's line of sight) and the camera waits for the part to appear
                      - parallel:
                          name: wait_near_exit_and_relocalize
                          success: all
                          children:
                            # (not before the part has left the cup and the chute's top)
                            - delay:
                                seconds: 0.4
                                child: {MoveTo: {name: near_exit, station: flipper_wait}}
                            - Localize: {name: relocalize, region: flipper_exit, segmenter: "${tray_segmenter}", bright_part_grey: 120,
                                         settle_time: 0.3, wait_for_part: 4.0, retry_period: 0.1,
                                         still_within: 0.005,
                                         ports: {target: /flipped_target, empty: /flipper_empty}}
                      - Pick: {name: pick_2, new_part: false, transit_speed: "${transit_speed}",
                               joint_speed: "${joint_speed}",
                               ports: {target: /flipped_target, part_tag: /in_flipper}}
                      - SetBlackboard: {name: out_of_flipper, key: /in_flipper, value: null}
            - parallel:
                name: brush_2_and_look_ahead
                success: all
                children:
                  - include:
                      file: brush_side.yaml
                      name: brush_2
                      params: {side: 2, brush_time_s: "${brush_time_s}", normal_force_n: "${normal_force_n}",
                               max_held_offset_m: "${max_held_offset_m}", attempts: "${brush_attempts}",
                               brush_speed: "${brush_speed}", transit_speed: "${transit_speed}",
                               joint_speed: "${joint_speed}", segmenter: "${segmenter}"}
                  - force_success:
                      child:
                        sequence:
                          name: look_ahead
                          children:
                            - Localize: {name: localize_next, region: origin_bin, segmenter: "${segmenter}", part_area: "${part_area_cm2}",
                                         ports: {empty: /bin_empty}}
                            - SetBlackboard: {name: mark_prelocalized, key: /prelocalized, value: true}
            - Place: {name: stow, station: destination_bin, transit_speed: "${transit_speed}",
                      joint_speed: "${joint_speed}"}
            - SetBlackboard: {name: reset_failures, key: /failed_cycles, value: 0}
      - sequence:
          name: handle_failed_part
          children:
            # a reject that fails (arm in protective stop with the part in the cup) must still be
            # counted, or the cell retries for ever without asking the operator
            - force_success:
                child:
                  selector:
                    name: reject_if_held
                    children:
                      - CheckBlackboard: {name: nothing_held, key: /held, op: "==", value: null}
                      - Place: {name: reject, station: reject_bin, final_state: rejected,
                                transit_speed: "${transit_speed}", joint_speed: "${joint_speed}"}
            # a part that came off the cup on the brush and could not be picked again still lies
            # there: the next part must not be brushed on top of it
            - force_success:
                child:
                  sequence:
                    name: part_left_on_brush
                    children:
                      - CheckBlackboard: {name: left_on_brush, key: /lost, op: "true"}
                      - OperatorPause: {name: ask_to_clear_brush, timeout_s: "${operator_timeout_s}",
                                        clear_station: brush, ports: {part: /lost_part},
                                        message: "a part came off the cup while brushing and could not be picked again: take it off the brush (or find it if it is not there) and put it in the reject bin, then resume"}
                      - SetBlackboard: {name: brush_cleared, key: /lost, value: false}
                      - ResetProtectiveStop: {name: unlock_after_brush_cleared}
            # a part that could not be picked out of the flipper's tray still lies there: the next
            # part must not be dropped onto it. One more pick to the reject bin, else the operator
            - force_success:
                child:
                  sequence:
                    name: part_left_in_flipper
                    children:
                      - CheckBlackboard: {name: left_in_flipper, key: /in_flipper, op: "!=", value: null}
                      - selector:
                          name: clear_tray_now
                          children:
                            - sequence:
                                name: reject_left_part
                                children:
                                  - Park: {name: clear_view_of_left_part, station: park,
                                           transit_speed: "${transit_speed}", joint_speed: "${joint_speed}"}
                                  - Localize: {name: look_for_left_part, region: flipper_exit, segmenter: "${tray_segmenter}", bright_part_grey: 120,
                                               ports: {target: /tray_target, empty: /tray_empty}}
                                  - Pick: {name: pick_left_part, new_part: false, transit_speed: "${transit_speed}",
                                           joint_speed: "${joint_speed}",
                                           ports: {target: /tray_target, part_tag: /in_flipper}}
                                  - Place: {name: reject_left_part_from_tray, station: reject_bin, final_state: rejected,
                                            transit_speed: "${transit_speed}", joint_speed: "${joint_speed}"}
                            # (a part wedged in the tray may still be on the cup, the arm stopped
                            # by the contact: the operator takes it off and unlocks the arm)
                            - sequence:
                                name: operator_clears_flipper
                                children:
                                  - OperatorPause: {name: ask_to_clear_flipper, timeout_s: "${operator_timeout_s}",
                                                    clear_station: flipper_exit, ports: {part: /in_flipper},
                                                    message: "a part could not be picked out of the flipper's tray: take it out (off the cup if it is on it; or find it if it is not there) and put it in the reject bin, then resume"}
                                  - SetBlackboard: {name: cup_emptied, key: /held, value: null}
                                  - ResetProtectiveStop: {name: unlock_after_flipper_cleared}
                      - SetBlackboard: {name: flipper_cleared, key: /in_flipper, value: null}
            - selector:
                name: stop_or_count
                children:
                  - sequence:
                      name: bin_empty
                      children:
                        - CheckBlackboard: {name: is_bin_empty, key: /bin_empty, op: "true"}
                        # one empty view is not enough (a bad frame): look again, arm out of view
                        - inverter:
                            child:
                              sequence:
                                name: look_again
                                children:
                                  - Park: {name: clear_view_again, station: park,
                                           transit_speed: "${transit_speed}", joint_speed: "${joint_speed}"}
                                  - Localize: {name: confirm_empty, region: origin_bin, segmenter: "${segmenter}", part_area: "${part_area_cm2}",
                                               settle_time: 0.5, ports: {empty: /bin_empty, avoid: /failed_picks}}
                        - CheckBlackboard: {name: still_empty, key: /bin_empty, op: "true"}
                        # a part dropped back into the flipper's tray is half-cleaned: reject it
                        # rather than leave it behind
                        - force_success:
                            child:
                              sequence:
                                name: clear_flipper_tray
                                children:
                                  - Park: {name: clear_view_of_tray, station: park,
                                           transit_speed: "${transit_speed}", joint_speed: "${joint_speed}"}
                                  - Localize: {name: look_in_tray, region: flipper_exit, segmenter: "${tray_segmenter}", bright_part_grey: 120,
                                               ports: {target: /tray_target, empty: /tray_empty}}
                                  - Pick: {name: pick_from_tray, new_part: false, transit_speed: "${transit_speed}",
                                           joint_speed: "${joint_speed}",
                                           ports: {target: /tray_target, part_tag: /in_flipper}}
                                  - Place: {name: reject_from_tray, station: reject_bin, final_state: rejected,
                                            transit_speed: "${transit_speed}", joint_speed: "${joint_speed}"}
                        - StopRun: {name: done, reason: "origin bin empty"}
                  - Counter: {name: count_failure, fail_at: "${max_failed_cycles}", ports: {count: /failed_cycles}}
                  # the operator checks the cell and answers `cell operator RUN_ID resume|abort`:
                  # resume clears the arm's protective stop and the count, abort ends the run
                  - sequence:
                      name: operator_needed
                      children:
                        - OperatorPause: {name: ask_operator, timeout_s: "${operator_timeout_s}",
                                          message: "${max_failed_cycles} failed parts in a row: check the cup, the bins and the arm (e-stop, protective stop), then resume or abort"}
                        - ResetProtectiveStop: {name: reset_arm}
                        - SetBlackboard: {name: failures_cleared, key: /failed_cycles, value: 0}
            - Fail: {name: part_failed, reason: "this part could not be decaked"}
