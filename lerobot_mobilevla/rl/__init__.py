"""Reinforcement learning stages of MobileVLA-R1.

- `grpo`: the GRPO stage (paper section "Reinforcement Learning"): `GRPOConfig`, `train_grpo`, the
  `PromptSource` / `PromptBatch` interface of the offline mode, `FramePromptSource`, `text_prompt_batcher`.
- Online mode (MuJoCo rollouts as groups): planned as `rollouts.py`, plugged in through
  `train_grpo(..., generate_fn=...)`.
"""
