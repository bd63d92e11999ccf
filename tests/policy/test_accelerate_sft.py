"""SFT under Accelerate: the real `accelerate launch --multi_gpu --num_processes 2 lerobot-train` on CPU (gloo) on a
tiny LeRobotDataset with CoT rows, against one process with the same global batch (2 x 2 = 4) and seed. The data
order is LeRobot's (EpisodeAwareSampler, sharded by Accelerate), the CoT targets are looked up by each frame's
dataset index on each rank, and the token-mean CE is normalised over the global batch
(`distributed.data_parallel_denominator`), so the loss curve and the final weights agree to float rounding."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import torch
from cli_env import accelerate_launch
from policy_cli_helpers import BIN, run_cli
from safetensors.torch import load_file

#: float32 summation order differs between DDP's bucketed all-reduce and one process's backward: 4 AdamW steps
#: at lr <= 2e-4 move weights by up to ~1e-3; the two runs agree to about 1e-6 (measured 9e-7).
WEIGHT_TOLERANCE = 1e-5
LOSS_TOLERANCE = 2e-3  # the losses as lerobot-train logs them (3 decimals)


def sft_args(dataset: Path, out: Path, batch_size: int) -> list[str]:
    return [str(BIN / "lerobot-train"), "--policy.type=mobilevla_r1", "--policy.device=cpu", "--policy.push_to_hub=false",
            "--dataset.repo_id=local/tiny", f"--dataset.root={dataset}", f"--output_dir={out}", "--steps=4",
            f"--batch_size={batch_size}", "--log_freq=1", "--save_freq=4", "--num_workers=0", "--wandb.enable=false",
            "--seed=3", "--policy.stop_loss_weight=3"]  # frame weights from the targets looked up by index


def logged_losses(log: str) -> list[float]:
    return [float(x) for x in re.findall(r"step:\d+ .*? loss:([0-9.]+)", log)]


def weights(out: Path) -> dict[str, torch.Tensor]:
    return load_file(out / "checkpoints" / "last" / "pretrained_model" / "model.safetensors")


@pytest.mark.e2e
def test_two_process_sft_matches_one_process_with_the_same_global_batch(cot_dataset, tmp_path):
    single = run_cli(sft_args(cot_dataset, tmp_path / "one", batch_size=4), tmp_path)
    assert single.returncode == 0, single.stderr[-4000:]
    # one thread a rank (run_cli's default): two ranks of two threads on two cores spun in gloo's waits
    double = run_cli([*accelerate_launch(2), *sft_args(cot_dataset, tmp_path / "two", batch_size=2)], tmp_path)
    log = double.stdout + double.stderr
    assert double.returncode == 0, log[-4000:]
    assert "Effective batch size: 2 x 2 = 4" in log  # two ranks, each a half of the global batch

    one, two = logged_losses(single.stdout + single.stderr), logged_losses(log)
    assert len(one) == len(two) == 4, (one, two)
    assert one == pytest.approx(two, abs=LOSS_TOLERANCE)
    first, second = weights(tmp_path / "one"), weights(tmp_path / "two")
    assert first.keys() == second.keys()
    gap = max((first[k].float() - second[k].float()).abs().max().item() for k in first)
    assert gap < WEIGHT_TOLERANCE, gap


def test_a_policy_without_depth_or_points_trains_no_parameter_of_their_towers(make_dataset, tmp_path):
    """The towers of a modality the policy never feeds would get no gradient (DDP then waits for them or needs
    find_unused_parameters): they are frozen, the rest trains."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy

    from lerobot_mobilevla.policy.configuration_mobilevla_r1 import MobileVLAR1Config

    root = make_dataset(tmp_path / "rgb", with_cot=False, episodes=1, frames=2, depth=False)
    policy = make_policy(MobileVLAR1Config(device="cpu", push_to_hub=False), ds_meta=LeRobotDatasetMetadata("local/tiny", root=root))
    trainable = {name for name, p in policy.named_parameters() if p.requires_grad}
    for part in ("depth_tower", "depth_projector", "point_encoder", "point_projector"):
        assert not any(f"model.{part}." in name for name in trainable), part
    assert any("model.mm_projector." in name for name in trainable) and any("model.llm." in name for name in trainable)
