"""Reinforcement learning stages of MobileVLA-R1.

- `grpo`: the GRPO stage (paper section "Reinforcement Learning"): `GRPOConfig`, `train_grpo`, the
  `PromptSource` / `PromptBatch` interface of the offline mode, `FramePromptSource`, `text_prompt_batcher`.
- `policy_bridge`: a `MobileVLAR1Policy` checkpoint for the loop (new LoRA adapter, frames -> `PromptBatch`,
  rewards bound to the policy's vocabulary, `pretrained_model` checkpoints).
- `rollouts`: the online mode (groups of MuJoCo rollouts from one seeded start), plugged in through
  `train_grpo(..., generate_fn=...)`.
- `visited`: the visited mode (prompts at the states the current policy reaches in the MuJoCo world, each
  labelled with the scripted expert's command there; the paper's rewards), a `PromptSource`.
- `stage`: the command `python -m lerobot_mobilevla.rl.stage` that `train.py` runs as stage 2.
- `distributed`: the stage on several processes under `accelerate launch` (groups split by rank, gradients
  reduced by Accelerate, rank 0 writes).
"""
