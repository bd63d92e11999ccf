"""Over-fitting check: on a handful of frames, training long enough makes greedy generation reproduce
each frame's CoT target exactly (through the real dataset, processors, recipe lookup and parser)."""

from __future__ import annotations

import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.factory import make_policy, make_pre_post_processors
from lerobot.utils.collate import lerobot_collate_fn

from lerobot_mobilevla.cot import parse_completion
from lerobot_mobilevla.policy import MobileVLAR1Config

FRAMES = [0, 5, 10]  # forward, stop, the other episode's turn


def test_greedy_generation_reproduces_targets_after_overfitting(cot_dataset):
    torch.manual_seed(0)
    dataset = LeRobotDataset("local/tiny", root=cot_dataset)
    cfg = MobileVLAR1Config(device="cpu", push_to_hub=False, recipe="mobilevla_cot_step")
    policy = make_policy(cfg, ds_meta=dataset.meta)
    pre, _ = make_pre_post_processors(cfg, dataset_stats=dataset.meta.stats)
    batch = pre(lerobot_collate_fn([dataset[i] for i in FRAMES]))
    targets = policy.targets_for(batch, batch["task"])
    assert all("m ahead" in t for t in targets)  # the step-level CoT rows, not the fallback

    optimizer = torch.optim.AdamW(policy.get_optim_params(), lr=3e-3)
    policy.train()
    for step in range(300):
        loss, _ = policy.forward(batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if step % 25 == 24 and loss.item() < 0.05:
            policy.eval()
            if policy.generate_completions(batch) == targets:
                break
            policy.train()
    policy.eval()
    generated = policy.generate_completions(batch)
    assert generated == targets, (loss.item(), generated, targets)
    expected = [parse_completion(t).as_vector().tolist() for t in targets]
    policy.reset()
    assert policy.select_action(batch).tolist() == expected
