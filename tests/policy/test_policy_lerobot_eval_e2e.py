"""`lerobot-eval` runs a `mobilevla_r1` checkpoint (trained by `lerobot-train` on our expert's data) in
our MuJoCo world, end to end in subprocesses, and writes eval_info.json and a video."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from policy_cli_helpers import BIN, run_cli


@pytest.mark.e2e
def test_lerobot_eval_runs_a_trained_mobilevla_checkpoint(tmp_path):
    data = tmp_path / "sim"
    gen = subprocess.run(
        [sys.executable, "-m", "lerobot_mobilevla.envs.generate_dataset", "--task", "go_to", "--episodes", "1",
         "--root", str(data), "--repo-id", "local/sim", "--seed", "0", "--image-size", "64"],
        capture_output=True, text=True, timeout=300,
    )
    assert gen.returncode == 0, gen.stderr[-3000:]
    run = tmp_path / "run"
    done = run_cli(
        [str(BIN / "lerobot-train"), "--policy.type=mobilevla_r1", "--policy.device=cpu", "--policy.push_to_hub=false",
         "--dataset.repo_id=local/sim", f"--dataset.root={data}", f"--output_dir={run}", "--steps=3", "--batch_size=2",
         "--save_freq=3", "--num_workers=0", "--wandb.enable=false"],
        tmp_path,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    checkpoint = run / "checkpoints" / "last" / "pretrained_model"
    out = tmp_path / "eval"
    done = run_cli(
        [str(BIN / "lerobot-eval"), f"--policy.path={checkpoint}", "--env.type=mobilevla_quard", "--env.task=go_to",
         "--env.image_size=64", "--eval.n_episodes=1", "--eval.batch_size=1", "--policy.device=cpu",
         "--policy.max_new_tokens=24", f"--output_dir={out}"],
        tmp_path,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    info = json.loads((out / "eval_info.json").read_text())
    overall = info["overall"]
    assert overall["n_episodes"] == 1 and 0.0 <= overall["pc_success"] <= 100.0
    assert list((out / "videos").rglob("*.mp4"))
