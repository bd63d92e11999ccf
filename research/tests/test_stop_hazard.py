"""research/stop_hazard.py on a real checkpoint and a real expert dataset: every frame lands in one band, the
expert's stop share of each band is the dataset's own (recomputed here from `action` and `expert.goal`), and the
policy's shares are shares of its decisions."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from cli_env import cli_env, load_script, refusal
from grpo_stage_helpers import REPO_ID

SCRIPT = Path(__file__).resolve().parents[1] / "stop_hazard.py"


def test_stop_hazard_bands_the_expert_frames_by_goal_distance(sft_checkpoint, expert_dataset, tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_mobilevla.cot import DEFAULT_ACTIONS

    out = tmp_path / "hazard.json"
    done = subprocess.run([sys.executable, str(SCRIPT), f"--policy-path={sft_checkpoint}", f"--dataset-root={expert_dataset}",
                           f"--repo-id={REPO_ID}", "--frames=1000", "--samples=2", "--batch-size=16", f"--json={out}"],
                          capture_output=True, text=True, timeout=300, env=cli_env(tmp_path))
    assert done.returncode == 0, done.stderr[-3000:]
    result = json.loads(out.read_text())
    dataset = LeRobotDataset(REPO_ID, root=expert_dataset)
    assert result["frames"] == len(dataset) and result["samples"] == 2
    goal = np.stack([dataset[i]["expert.goal"].numpy() for i in range(len(dataset))])
    stop = np.array([round(float(dataset[i]["action"][3])) == DEFAULT_ACTIONS.index("stop") for i in range(len(dataset))])
    hazard = load_script(SCRIPT, "stop_hazard")
    bands = result["bands"]
    assert sum(row["frames"] for row in bands.values()) == len(dataset)
    for lower, upper, label in hazard.bands():
        in_band = (goal[:, 0] >= lower) & (goal[:, 0] < upper)
        if not in_band.any():
            assert label not in bands
            continue
        row = bands[label]
        assert row["frames"] == int(in_band.sum())
        assert row["expert_stop"] == pytest.approx(float(stop[in_band].mean()))
        assert row["policy_stop"] * 2 * row["frames"] == pytest.approx(round(row["policy_stop"] * 2 * row["frames"]))
        assert f"| {label} | {row['frames']} | {row['expert_stop']:.3f} | {row['policy_stop']:.3f} |" in done.stdout


def test_stop_hazard_refuses_a_dataset_that_is_no_lerobot_dataset(sft_checkpoint, tmp_path, capsys):
    main = load_script(SCRIPT, "stop_hazard").main
    error = refusal(main, [f"--policy-path={sft_checkpoint}", f"--dataset-root={tmp_path}", f"--repo-id={REPO_ID}"], capsys)
    assert f"--dataset-root={tmp_path}: not a LeRobotDataset (no meta/info.json)" in error


def test_still_history_puts_the_newest_frame_in_every_past_slot():
    import torch

    hazard = load_script(SCRIPT, "stop_hazard")
    rgb = torch.rand(2, 3, 3, 8, 8)  # (B, T, C, H, W), oldest first
    still = hazard.still_history(rgb)
    assert still.shape == rgb.shape
    assert all(torch.equal(still[:, t], rgb[:, -1]) for t in range(3)) and not torch.equal(rgb[:, 0], rgb[:, -1])
    with pytest.raises(SystemExit, match="reads one RGB frame"):
        hazard.still_history(rgb[:, -1])


def test_far_stop_rates_split_the_far_frames_by_the_goal_bearing():
    hazard = load_script(SCRIPT, "stop_hazard")
    distances = np.array([0.5, 2.0, 3.0, 4.0])
    bearings = np.radians([80.0, 10.0, -60.0, -30.0])  # the near frame is left out; 2 far in view, 1 out
    stops = np.array([[True], [False], [True], [True]])
    rows = hazard.far_stop_rates_by_view(distances, bearings, stops)
    assert rows == {"in view": {"frames": 2, "policy_stop": 0.5}, "out of view": {"frames": 1, "policy_stop": 1.0}}
    assert hazard.far_stop_rates_by_view(distances[:1], bearings[:1], stops[:1]) == {}
