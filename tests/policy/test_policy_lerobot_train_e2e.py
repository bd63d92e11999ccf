"""`lerobot-train --policy.type=mobilevla_r1` for real, in a subprocess, on tiny LeRobotDatasets; then the
checkpoint reloads offline (weights, tokenizer, processors) and drives `select_action`."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from policy_cli_helpers import BIN, run_cli

from lerobot_mobilevla.cot import DEFAULT_LIMITS


def train(dataset: Path, out: Path, tmp_path: Path, steps: int, extra: tuple[str, ...] = ()) -> subprocess.CompletedProcess:
    return run_cli(
        [str(BIN / "lerobot-train"), "--policy.type=mobilevla_r1", "--policy.device=cpu", "--policy.push_to_hub=false",
         "--dataset.repo_id=local/tiny", f"--dataset.root={dataset}", f"--output_dir={out}", f"--steps={steps}",
         "--batch_size=4", "--log_freq=5", f"--save_freq={steps}", "--num_workers=0", "--wandb.enable=false",
         "--policy.optimizer_lr=1e-3", "--policy.scheduler_warmup_steps=2", *extra],
        tmp_path,
    )


def logged_losses(log: str) -> list[float]:
    return [float(x) for x in re.findall(r"step:\d+ .*?loss:([0-9.]+)", log)]


def test_lerobot_train_help_lists_policy_and_options(capsys, monkeypatch):
    """`lerobot-train`'s own entry point (plugin discovery included), run in this process: a subprocess would pay
    its imports again to print the help; the trainings below run it in subprocesses."""
    from lerobot.scripts.lerobot_train import main

    monkeypatch.setattr(sys, "argv", ["lerobot-train", "--policy.type=mobilevla_r1", "--help"])
    with pytest.raises(SystemExit) as done:
        main()
    assert done.value.code in (0, None)
    out = capsys.readouterr().out
    for option in ("--policy.preset", "--policy.recipe", "--policy.n_action_steps", "--policy.lora_r", "--policy.depth_unit"):
        assert option in out, option
    assert "mobilevla_r1" in out


def _reload_and_act(checkpoint: Path, dataset: Path) -> tuple[torch.Tensor, list[str]]:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_mobilevla.policy.modeling_mobilevla_r1 import MobileVLAR1Policy

    policy = MobileVLAR1Policy.from_pretrained(checkpoint)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
    sample = LeRobotDataset("local/tiny", root=dataset)[3]
    obs = {k: v for k, v in sample.items() if k.startswith("observation.")}
    obs["task"] = sample["task"]
    policy.reset()
    action = post(policy.select_action(pre(obs)))
    return action, policy.last_reasoning


@pytest.mark.e2e
def test_train_with_cot_rows_loss_falls_checkpoint_reloads(cot_dataset, tmp_path, monkeypatch):
    out = tmp_path / "run"
    done = train(cot_dataset, out, tmp_path, steps=30)
    assert done.returncode == 0, (done.stdout[-2000:], done.stderr[-4000:])
    losses = logged_losses(done.stdout + done.stderr)
    assert len(losses) >= 5 and losses[-1] < 0.7 * losses[0], losses
    checkpoint = out / "checkpoints" / "last" / "pretrained_model"
    for name in ("config.json", "model.safetensors", "tokenizer.json", "tokenizer_config.json",
                 "policy_preprocessor.json", "policy_postprocessor.json"):
        assert (checkpoint / name).is_file(), name
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    action, reasoning = _reload_and_act(checkpoint, cot_dataset)
    assert action.shape == (1, 4) and torch.isfinite(action).all()
    limits = torch.tensor(DEFAULT_LIMITS.as_array(), dtype=torch.float32)
    assert (action[0, :3].abs() <= limits + 1e-6).all()
    assert len(reasoning) == 1 and isinstance(reasoning[0], str)


def test_train_with_past_frames_and_act_on_an_episode_in_closed_loop(cot_dataset, tmp_path, monkeypatch):
    """`--policy.num_frames=2 --policy.frame_stride=2`: lerobot-train reads the past frames through its delta
    timestamps; the reloaded checkpoint keeps its own history when stepped frame by frame. With LoRA through its one
    home (`--policy.use_lora=true --policy.lora_r=4`) and the network's `model_overrides` from the command line."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_mobilevla.policy.modeling_mobilevla_r1 import MobileVLAR1Policy

    out = tmp_path / "run"
    done = train(cot_dataset, out, tmp_path, steps=4, extra=("--policy.num_frames=2", "--policy.frame_stride=2", "--policy.use_lora=true", "--policy.lora_r=4",
                                                                  '--policy.model_overrides={"tokens_per_image": 9}'))
    assert done.returncode == 0, done.stderr[-4000:]
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    checkpoint = out / "checkpoints" / "last" / "pretrained_model"
    policy = MobileVLAR1Policy.from_pretrained(checkpoint)
    assert (policy.config.num_frames, policy.config.frame_stride) == (2, 2)
    assert policy.config.observation_delta_indices == [-2, 0]
    assert policy.prompt_text("go").count("<image>") == 2 * 9 and "num_frames" not in policy.config.model
    assert policy.model.llm.peft_config["default"].r == 4  # the adapter trained, saved and rebuilt
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
    dataset = LeRobotDataset("local/tiny", root=cot_dataset)
    policy.config.max_new_tokens = 16
    policy.reset()
    for i in range(4):  # the first episode, one control step at a time
        sample = dataset[i]
        obs = {k: v for k, v in sample.items() if k.startswith("observation.")}
        action = post(policy.select_action({**pre(obs), "task": [sample["task"]]}))
        assert action.shape == (1, 4) and torch.isfinite(action).all()
    assert len(policy._history.frames) == 3  # (2 - 1) * 2 + 1 frames kept


@pytest.mark.e2e
def test_train_without_cot_rows_uses_canonical_answers(plain_dataset, tmp_path):
    """Also with the stop weight on: it reads each frame's target by its index, which lerobot-train hands the policy."""
    out = tmp_path / "run"
    done = train(plain_dataset, out, tmp_path, steps=10,
                 extra=("--policy.stop_loss_weight=3",))
    assert done.returncode == 0, done.stderr[-4000:]
    checkpoint = out / "checkpoints" / "last" / "pretrained_model"
    assert (checkpoint / "model.safetensors").is_file()
    saved = json.loads((checkpoint / "config.json").read_text())
    assert saved["stop_loss_weight"] == 3.0
    assert logged_losses(done.stdout + done.stderr)


def test_dataset_without_rgb_camera_is_refused_with_the_expected_form(tmp_path, make_dataset):
    dataset = make_dataset(tmp_path / "norgb", with_cot=False, episodes=1, rgb=False)
    done = train(dataset, tmp_path / "run", tmp_path, steps=2)
    assert done.returncode != 0
    assert "mobilevla_r1 needs an RGB camera" in done.stderr and "(3, H, W)" in done.stderr
