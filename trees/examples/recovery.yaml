# Failure handling on generic leaves: a step that overruns its timeout is halted and retried,
# a reactive guard aborts a long wait when a flag is raised, and a fallback records the failure.
tree: recovery
params:
  step_s: {type: float, default: 0.8, doc: "how long the step takes (s)"}
  limit_s: {type: float, default: 0.5, doc: "timeout per attempt (s)"}
blackboard:
  /abort: false
root:
  selector:
    name: main
    children:
      - sequence:
          name: work
          children:
            - retry:
                attempts: 2
                child:
                  timeout:
                    seconds: "${limit_s}"
                    child: {Wait: {name: step, seconds: "${step_s}"}}
            - Log: {message: "step done"}
      - sequence:
          name: recover
          children:
            - EmitEvent: {kind: part_state, data: {state: rejected}}
            - parallel:
                success: one
                children:
                  - guard:
                      key: /abort
                      value: false
                      child: {Wait: {name: cool_down, seconds: 2.0}}
                  - sequence:
                      children:
                        - Wait: {name: operator, seconds: 0.6}
                        - SetBlackboard: {key: /abort, value: true}
                        - Wait: {name: hold, seconds: 0.3}
            - SetBlackboard: {name: reset_abort, key: /abort, value: false}
