# Step-level CoT (MobileVLA-CoT-Step): the target is the frame's own reasoning and executable command.
# Frames without a cot_step row train on the canonical answer of their `action` (empty think).
bindings:
  cot: "emitted_at(t, style=cot_step, role=assistant)"
messages:
  - {role: user, content: "${task}", stream: high_level}
  - {role: assistant, content: "${cot}", stream: high_level, target: true, if_present: cot}
