# All three granularities of MobileVLA-CoT, mostly step-level (the executable answers).
blend:
  step:
    weight: 0.7
    bindings:
      cot: "emitted_at(t, style=cot_step, role=assistant)"
    messages:
      - {role: user, content: "${task}", stream: high_level}
      - {role: assistant, content: "${cot}", stream: high_level, target: true, if_present: cot}
  navigation:
    weight: 0.15
    bindings:
      cot: "active_at(t, style=cot_nav, role=assistant)"
    messages:
      - {role: user, content: "${task}", stream: high_level}
      - {role: assistant, content: "${cot}", stream: high_level, target: true, if_present: cot}
  episode:
    weight: 0.15
    bindings:
      cot: "active_at(t, style=cot_episode, role=assistant)"
    messages:
      - {role: user, content: "${task}", stream: high_level}
      - {role: assistant, content: "${cot}", stream: high_level, target: true, if_present: cot}
