# Smallest useful tree: count parts, wait, log; stop after `parts` cycles.
tree: hello
doc: counts to ${parts} with a pause per part, then stops the run
params:
  parts: {type: int, default: 3, doc: "parts to process"}
  pause_s: {type: float, default: 0.5, doc: "time per part (s)"}
root:
  selector:
    name: main
    children:
      - sequence:
          name: work
          children:
            - Counter: {name: count, fail_at: "${parts}", ports: {count: /parts_done}}
            - Wait: {name: pause, seconds: "${pause_s}"}
            - Log: {message: "part done"}
      - StopRun: {reason: "all ${parts} parts done"}
