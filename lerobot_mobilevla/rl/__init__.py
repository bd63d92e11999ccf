"""Reinforcement learning stages of MobileVLA-R1.

- `grpo`: the GRPO loop (paper section "Reinforcement Learning"): `GRPOConfig`, `train_grpo`, the
  `PromptSource` / `PromptBatch` interface of the offline mode, `FramePromptSource`, `text_prompt_batcher`.
- `policy_bridge`: a `MobileVLAR1Policy` checkpoint for the loop (new LoRA adapter, frames -> `PromptBatch`,
  rewards bound to the policy's vocabulary, `pretrained_model` checkpoints).
- `episodes`: the episodes mode (groups of whole sampled MuJoCo episodes from one seeded start, rewarded by
  their success), plugged in through `train_grpo(..., generate_fn=...)`; `rollouts`: its envs and batches.
- `stage_config`: the stage's typed settings (draccus); `stage`: the command `python -m lerobot_mobilevla.rl.stage`
  that `train.py` runs as stage 2, one run or rounds of runs and their weight averages (`weight_average`).
- `distributed`: the stage on several processes under `accelerate launch` (groups split by rank, gradients
  reduced by Accelerate, rank 0 writes).
"""
