"""research/observation_reliance.py on a real checkpoint and a real expert dataset: the figures it prints
are the ones its JSON holds, the constant row is the dataset-mean command's error computed here again."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from cli_env import cli_env, load_script, refusal
from grpo_stage_helpers import REPO_ID

SCRIPT = Path(__file__).resolve().parents[1] / "observation_reliance.py"


def test_observation_reliance_compares_real_shuffled_and_constant(sft_checkpoint, expert_dataset, tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    out = tmp_path / "figures.json"
    done = subprocess.run([sys.executable, str(SCRIPT), f"--policy-path={sft_checkpoint}", f"--dataset-root={expert_dataset}",
                           f"--repo-id={REPO_ID}", "--frames=1000", "--batch-size=16", f"--json={out}"],
                          capture_output=True, text=True, timeout=240, env=cli_env(tmp_path))
    assert done.returncode == 0, done.stderr[-3000:]
    result = json.loads(out.read_text())
    dataset = LeRobotDataset(REPO_ID, root=expert_dataset)
    assert result["frames"] == len(dataset)  # --frames larger than the dataset: all of its frames
    figures = result["figures"]
    for name in ("real observations", "shuffled observations"):
        row = figures[name]
        assert 0.0 <= row["action_acc"] <= 1.0 and all(np.isfinite(row[k]) for k in ("vx_err", "vy_err", "wz_err"))
        assert 0.0 <= row["exact_format"] <= row["parsed_ok"] <= 1.0  # the exact template always parses
        assert f"| {name} | " in done.stdout and f"{row['wz_err']:.3f}" in done.stdout
    actions = np.stack([dataset[i]["action"].numpy() for i in range(len(dataset))])
    expected = np.abs(actions[:, :3] - actions[:, :3].mean(axis=0)).mean(axis=0)
    constant = figures["constant (dataset mean)"]
    assert [constant["vx_err"], constant["vy_err"], constant["wz_err"]] == pytest.approx(expected.tolist(), abs=1e-5)
    # the side rows: the expert's own turns against its goal's side, recomputed here on the frames 10-45 deg off
    bearing = np.degrees([float(dataset[i]["expert.goal"][1]) for i in range(len(dataset))])
    sided = (np.abs(bearing) > 10) & (np.abs(bearing) < 45)
    expert_side = figures["expert (the frames' own commands)"]["turn_side_acc"]
    if sided.any():
        assert expert_side == pytest.approx(float((np.sign(actions[sided, 2]) == np.sign(bearing[sided])).mean()))
        for name in ("real observations", "shuffled observations"):
            assert all(0.0 <= figures[name][k] <= 1.0 for k in ("stated_side_acc", "turn_side_acc"))
    else:
        assert np.isnan(expert_side)
    for name in ("real observations", "shuffled observations"):  # out of view: nan where no frame is 45-150 deg off
        for key in ("stated_side_acc_out_of_view", "turn_side_acc_out_of_view"):
            assert np.isnan(figures[name][key]) or 0.0 <= figures[name][key] <= 1.0, key


def test_side_agreement_counts_the_frames_in_view_with_a_side():
    side_agreement = load_script(SCRIPT, "observation_reliance").side_agreement
    truth = np.array([20.0, -30.0, 5.0, 90.0, -15.0])  # 5 deg: no side; 90 deg: out of view
    predicted = np.array([3.0, 12.0, -40.0, -90.0, np.nan])  # right, wrong, (ignored), (ignored), none stated
    assert side_agreement(predicted, truth) == pytest.approx(1 / 3)
    assert np.isnan(side_agreement(predicted, np.array([0.0, 1.0, 2.0, 160.0, 170.0])))
    assert side_agreement(predicted, truth, band=(45.0, 150.0)) == 0.0  # frame 3 only: 90 deg left, turned right


def test_observation_reliance_refuses_a_directory_that_is_no_checkpoint(expert_dataset, tmp_path, capsys):
    main = load_script(SCRIPT, "observation_reliance").main
    error = refusal(main, [f"--policy-path={tmp_path}", f"--dataset-root={expert_dataset}", f"--repo-id={REPO_ID}"], capsys)
    assert "not a pretrained_model directory (no config.json)" in error
