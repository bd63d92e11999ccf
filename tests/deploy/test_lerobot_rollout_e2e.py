"""LeRobot 0.6.1's own `lerobot-rollout` drives `--robot.type=mobilevla_sim` with a shipped checkpoint, for
real, in subprocesses: `--strategy.type=base` for the requested duration and `--strategy.type=episodic`
recording a dataset. Both exit 0; the robot receives all four keys of `ACTION_NAMES`, the action id
included (rollout keeps only keys ending in `.pos` / `.vel`); the checkpoint, trained on a dataset's point
cloud, runs from the robot's depth; each decision's reasoning is in the log and, for episodic, in a JSONL
in the dataset's meta folder whose commands are the recorded actions."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from cli_env import cli_env

from lerobot_mobilevla.cot import DEFAULT_ACTIONS
from lerobot_mobilevla.robots.instruction import scene_instruction
from lerobot_mobilevla.robots.sim_robot import ACTION_NAMES

BIN = Path(sys.executable).parent
REPO = Path(__file__).resolve().parents[2]
CHECKPOINT = REPO / "checkpoints" / "tiny_scenes_stop_sft"
pytestmark = pytest.mark.e2e


def rollout_args(tmp_path: Path, name: str, strategy: list[str]) -> list[str]:
    return [str(BIN / "lerobot-rollout"), *strategy, f"--policy.path={CHECKPOINT}", "--robot.type=mobilevla_sim",
            "--robot.task=go_to", "--robot.seed=0", "--robot.image_size=64", "--fps=10",
            "--policy.n_action_steps=5",  # a decision held 0.5 s: a loaded 2-core machine decides in about 1-3 s
            f"--robot.command_log={tmp_path / f'{name}_commands.jsonl'}",
            f"--robot.calibration_dir={tmp_path / 'calib'}", "--play_sounds=false"]


def received(path: Path) -> list[dict]:
    lines = [json.loads(line) for line in path.read_text().splitlines()]
    assert lines, f"{path}: the robot received no command"
    return lines


def test_base_and_episodic_rollout_drive_the_sim_robot(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    instruction = scene_instruction("go_to", 0)
    root = tmp_path / "rollout_data"
    reasoning = root / "meta" / "mobilevla_reasoning.jsonl"
    runs = {
        "base": rollout_args(tmp_path, "base", ["--strategy.type=base", "--duration=5", f"--task={instruction}"]),
        "episodic": rollout_args(tmp_path, "episodic", [
            "--strategy.type=episodic", "--dataset.repo_id=local/rollout_sim", f"--dataset.root={root}",
            "--dataset.num_episodes=1", "--dataset.episode_time_s=5", "--dataset.reset_time_s=0",
            f"--dataset.single_task={instruction}", "--dataset.push_to_hub=false", f"--policy.reasoning_log={reasoning}"]),
    }
    env = cli_env(tmp_path)
    env.pop("DISPLAY", None)
    logs = {}
    for name, args in runs.items():  # one after the other: side by side, a loaded 2-core machine decides too slowly
        started = time.monotonic()
        done = subprocess.run(args, capture_output=True, text=True, env=env, stdin=subprocess.DEVNULL, timeout=300)
        logs[name] = done.stdout + done.stderr
        assert done.returncode == 0, f"{name}:\n{logs[name][-4000:]}"
        assert time.monotonic() - started >= 5
    assert "Duration limit reached (5s)" in logs["base"]

    for name in runs:
        commands = received(tmp_path / f"{name}_commands.jsonl")
        for line in commands:
            assert list(line["received"]) == list(ACTION_NAMES), line  # vx, vy, wz and the action id
            action_id = line["received"]["action_id.pos"]
            assert action_id == int(action_id) and 0 <= action_id < len(DEFAULT_ACTIONS)
            assert line["command"] == [line["received"][k] for k in ACTION_NAMES]  # within limits: sent as received
        assert "mobilevla_r1 decision: episode 0 frame 0 -> " in logs[name]  # a log line per decision

    ds = LeRobotDataset("local/rollout_sim", root=root)
    assert ds.meta.features["action"]["names"] == list(ACTION_NAMES)
    assert ds.meta.features["observation.images.depth"]["info"]["depth_unit"] == "mm"
    assert ds.meta.total_episodes == 1 and ds.num_frames >= 1
    records = [json.loads(line) for line in reasoning.read_text().splitlines()]
    assert records and {r["episode"] for r in records} == {0} and all(r["task"] == instruction for r in records)
    for record in records:
        assert "<answer>" in record["text"] and record["parsed_ok"]
        if record["frame"] < ds.num_frames:  # the decision made at a recorded frame is that frame's action
            frame = ds[int(ds.meta.episodes["dataset_from_index"][0]) + record["frame"]]
            np.testing.assert_allclose(frame["action"].numpy(), record["command"], atol=1e-4)
