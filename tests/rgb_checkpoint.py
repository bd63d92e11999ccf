"""`rgb_only_checkpoint`: a tiny RGB-only `mobilevla_r1` saved with its processors, for the robots whose
cameras give RGB only (LeKiwi, the Go2's front camera); shared by tests/deploy and tests/robots. Untrained it
answers the CoT contract's safe stop; `fit` makes it answer one command instead (a few seconds of steps)."""

from __future__ import annotations

from pathlib import Path

import torch

FIT_STEPS = 150


def _decides(policy, height: int, width: int) -> list[float]:
    policy.eval()
    policy.reset()
    with torch.inference_mode():
        batch = {"observation.images.rgb": torch.rand(1, 3, height, width), "task": ["go to the red chair"]}
        return policy.select_action(batch)[0].tolist()


def rgb_only_checkpoint(path: Path, height: int = 48, width: int = 64, fit: list[float] | None = None) -> Path:
    """The checkpoint saved at `path`: input `observation.images.rgb` (3, height, width), a 4-value action.
    `fit` ([vx, vy, wz, action id] within the policy's limits): train on random images labelled with it until
    the greedy decision is that command (RuntimeError after FIT_STEPS)."""
    from lerobot.configs import FeatureType, PolicyFeature

    from lerobot_mobilevla.policy import MobileVLAR1Config
    from lerobot_mobilevla.policy.modeling_mobilevla_r1 import MobileVLAR1Policy
    from lerobot_mobilevla.policy.processor_mobilevla_r1 import make_mobilevla_r1_pre_post_processors

    torch.manual_seed(0)
    config = MobileVLAR1Config(input_features={"observation.images.rgb": PolicyFeature(FeatureType.VISUAL, (3, height, width))},
                               output_features={"action": PolicyFeature(FeatureType.ACTION, (4,))},
                               max_new_tokens=4 if fit is None else 48, device="cpu")
    policy = MobileVLAR1Policy(config)
    if fit is not None:
        optimizer = torch.optim.AdamW([p for p in policy.parameters() if p.requires_grad], lr=1e-3)
        threads = torch.get_num_threads()
        torch.set_num_threads(1)  # 2 threads on the 2 shared cores beside a subprocess: 3x slower
        try:
            _fit(policy, optimizer, fit, height, width)
        finally:
            torch.set_num_threads(threads)
    policy.save_pretrained(path)
    for pipeline in make_mobilevla_r1_pre_post_processors(config):
        pipeline.save_pretrained(path)
    return path


def _fit(policy, optimizer, fit: list[float], height: int, width: int) -> None:
    for step in range(1, FIT_STEPS + 1):
        policy.train()
        batch = {"observation.images.rgb": torch.rand(2, 3, height, width), "task": ["go to the red chair"] * 2,
                 "action": torch.tensor([fit] * 2)}
        loss, _ = policy.forward(batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if step % 10 == 0 and _decides(policy, height, width) == torch.tensor(fit).tolist():
            break
    else:
        raise RuntimeError(f"the RGB-only policy does not decide {fit} after {FIT_STEPS} steps")
