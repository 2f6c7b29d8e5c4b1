# The decaking shape with generic leaves only: localize -> pick -> brush bottom -> flip ->
# brush top -> stow, with retries, a guard and a timeout. Device behaviours replace the Waits.
tree: decake_like
params:
  brush_time_s: {type: float, default: 1.0, doc: "brushing time per side (s)"}
  attempts: {type: int, default: 2}
blackboard:
  /cell/estop: false
root:
  guard:
    key: /cell/estop
    op: "=="
    value: false
    child:
      sequence:
        name: cycle
        children:
          - retry:
              attempts: "${attempts}"
              child:
                sequence:
                  name: localize_pick
                  children:
                    - Wait: {name: localize, seconds: 0.2}
                    - SetBlackboard: {key: /part/pose, value: [0.5, 0.0, 0.1]}
                    - CheckBlackboard: {key: /part/pose, op: exists}
                    - Wait: {name: pick, seconds: 0.4}
          - include: {file: brush_side.yaml, name: brush_bottom, params: {side: bottom, brush_time_s: "${brush_time_s}"}}
          - Wait: {name: flip, seconds: 0.5}
          - include: {file: brush_side.yaml, name: brush_top, params: {side: top, brush_time_s: "${brush_time_s}"}}
          - parallel:
              success: all
              children:
                - Wait: {name: stow, seconds: 0.3}
                - EmitEvent: {kind: part_state, data: {state: stowed}}
