# A subtree included twice with different parameters (see decake_like.yaml).
params:
  side: {type: str, doc: "which side"}
  brush_time_s: {type: float, default: 2.0}
root:
  sequence:
    name: brush
    children:
      - EmitEvent: {kind: brush_start, data: {side: "${side}"}}
      - timeout:
          seconds: 30
          child:
            Wait: {name: brushing, seconds: "${brush_time_s}"}
      - SetBlackboard: {key: "/brushed_${side}", value: true}
