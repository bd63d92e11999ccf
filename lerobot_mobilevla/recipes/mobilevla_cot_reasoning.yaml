# The paper's cold start, part 1 (MobileVLA-CoT-Episode + -Nav): teach the reasoning format.
blend:
  episode:
    weight: 0.5
    bindings:
      cot: "active_at(t, style=cot_episode, role=assistant)"
    messages:
      - {role: user, content: "${task}", stream: high_level}
      - {role: assistant, content: "${cot}", stream: high_level, target: true, if_present: cot}
  navigation:
    weight: 0.5
    bindings:
      cot: "active_at(t, style=cot_nav, role=assistant)"
    messages:
      - {role: user, content: "${task}", stream: high_level}
      - {role: assistant, content: "${cot}", stream: high_level, target: true, if_present: cot}
