"""`lerobot-record --robot.type=mobilevla_sim --teleop.type=mobilevla_scripted` for real, in a subprocess:
it writes a LeRobotDataset (RGB, depth, state, the four action names, the instruction) that loads with
`LeRobotDataset` and on which `lerobot-train --policy.type=mobilevla_r1` runs; and `--help` shows the
keyboard teleoperator's keys."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from cli_env import cli_env

from lerobot_mobilevla.cot import DEFAULT_ACTIONS
from lerobot_mobilevla.envs.world import STATE_NAMES
from lerobot_mobilevla.robots.instruction import scene_instruction

BIN = Path(sys.executable).parent
SIZE, FPS, EPISODE_S = 32, 10, 1.5
pytestmark = pytest.mark.e2e


def run_cli(args: list[str], tmp_path: Path, timeout: int = 300) -> subprocess.CompletedProcess:
    env = cli_env(tmp_path)
    env.pop("DISPLAY", None)
    return subprocess.run(args, capture_output=True, text=True, timeout=timeout, env=env, stdin=subprocess.DEVNULL)


def test_record_with_scripted_teleop_then_train(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = tmp_path / "rec"
    instruction = scene_instruction("go_to", 2)
    done = run_cli(
        [str(BIN / "lerobot-record"), "--robot.type=mobilevla_sim", "--robot.task=go_to", "--robot.seed=2",
         f"--robot.image_size={SIZE}", f"--robot.episode_time_s={EPISODE_S}", f"--robot.fps={FPS}",
         f"--robot.calibration_dir={tmp_path / 'calib'}", "--teleop.type=mobilevla_scripted",
         f"--teleop.calibration_dir={tmp_path / 'calib'}", "--dataset.repo_id=local/rec", f"--dataset.root={root}",
         f"--dataset.fps={FPS}", "--dataset.num_episodes=2", f"--dataset.episode_time_s={EPISODE_S}",
         "--dataset.reset_time_s=0", "--dataset.push_to_hub=false", f"--dataset.single_task={instruction}",
         "--display_data=false", "--play_sounds=false"],
        tmp_path,
    )
    assert done.returncode == 0, done.stderr[-4000:]
    assert f"instruction for --dataset.single_task: {instruction!r}" in done.stderr

    ds = LeRobotDataset("local/rec", root=root)
    feats = ds.meta.features
    assert feats["observation.images.rgb"]["shape"] == (SIZE, SIZE, 3)
    assert feats["observation.images.depth"]["shape"] == (SIZE, SIZE, 1)
    assert feats["observation.images.depth"]["info"]["is_depth_map"] is True
    assert feats["observation.state"]["names"] == list(STATE_NAMES)
    assert feats["action"]["names"] == ["x.vel", "y.vel", "theta.vel", "action_id.pos"]
    assert ds.meta.total_episodes == 2 and ds.meta.robot_type == "mobilevla_sim"
    assert 2 * 8 <= ds.num_frames <= 2 * EPISODE_S * FPS + 2, ds.num_frames  # slower on a loaded machine
    first = [ds[int(ds.meta.episodes["dataset_from_index"][e])] for e in range(2)]
    for sample in first:
        assert sample["task"] == instruction
        depth_mm = sample["observation.images.depth"]
        assert depth_mm.shape == (1, SIZE, SIZE) and 100 < float(depth_mm.mean()) < 10_000  # decoded in mm
    # each recorded episode restarts the scene: same start, same expert command, (nearly) the same image
    assert np.array_equal(first[0]["action"].numpy(), first[1]["action"].numpy())
    assert float((first[0]["observation.images.rgb"] - first[1]["observation.images.rgb"]).abs().mean()) < 0.02
    actions = np.stack([ds[i]["action"].numpy() for i in range(ds.num_frames)])
    assert set(np.unique(actions[:, 3])) <= set(range(len(DEFAULT_ACTIONS)))
    assert actions[:, 0].max() > 0.1  # the expert drove forward

    out = tmp_path / "train"
    done = run_cli(
        [str(BIN / "lerobot-train"), "--policy.type=mobilevla_r1", "--policy.device=cpu", "--policy.push_to_hub=false",
         "--dataset.repo_id=local/rec", f"--dataset.root={root}", f"--output_dir={out}", "--steps=2", "--batch_size=2",
         "--log_freq=1", "--save_freq=2", "--num_workers=0", "--wandb.enable=false"],
        tmp_path,
    )
    assert done.returncode == 0, done.stderr[-4000:]
    assert "step:2 " in done.stdout + done.stderr
    assert (out / "checkpoints" / "last" / "pretrained_model" / "model.safetensors").is_file()


def test_record_help_documents_the_keyboard_keys(tmp_path):
    done = run_cli([str(BIN / "lerobot-record"), "--robot.type=mobilevla_sim", "--teleop.type=mobilevla_keyboard", "--help"],
                   tmp_path, timeout=180)
    assert done.returncode == 0, done.stderr[-3000:]
    text = " ".join(done.stdout.split())
    for fragment in ("W/S forward/backward", "J/L turn left/right", "space stop", "1/2/3/4 gestures",
                     "--teleop.turn_rate", "--robot.episode_time_s", "--robot.task"):
        assert fragment in text, fragment
