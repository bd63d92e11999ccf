"""`lerobot-eval --env.type=mobilevla_quard` end to end with a real ACT checkpoint trained on our expert's data."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from cli_env import cli_env

BIN = Path(sys.executable).parent


def run(args, tmp_path, timeout=400):
    env = cli_env(tmp_path)
    out = subprocess.run(args, capture_output=True, text=True, timeout=timeout, env=env)
    assert out.returncode == 0, f"{args[0]} failed:\n{out.stdout[-3000:]}\n{out.stderr[-3000:]}"
    return out


@pytest.mark.e2e
def test_lerobot_eval_with_act_trained_on_expert_data(tmp_path):
    if shutil.which("lerobot-train", path=str(BIN)) is None:
        pytest.skip("lerobot CLIs are not installed next to this interpreter")
    data = tmp_path / "sim"
    # ACT takes 3-channel cameras only: an RGB-only dataset (no depth camera) from the expert
    run([sys.executable, "-m", "lerobot_mobilevla.envs.generate_dataset", "--task", "go_to", "--episodes", "1",
         "--root", str(data), "--repo-id", "local/sim_act", "--seed", "0", "--image-size", "32", "--no-depth",
         "--no-points"], tmp_path)
    train_dir = tmp_path / "act"
    run([str(BIN / "lerobot-train"), "--dataset.repo_id=local/sim_act", f"--dataset.root={data}", "--policy.type=act",
         "--policy.pretrained_backbone_weights=null", "--policy.push_to_hub=false", "--policy.device=cpu",
         "--policy.dim_model=32", "--policy.dim_feedforward=64", "--policy.n_heads=2", "--policy.n_encoder_layers=1",
         "--policy.n_decoder_layers=1", "--policy.chunk_size=4", "--policy.n_action_steps=4", "--policy.use_vae=false",
         "--steps=2", "--batch_size=2", "--num_workers=0", "--save_freq=2", "--log_freq=1", "--wandb.enable=false",
         f"--output_dir={train_dir}"], tmp_path)
    ckpt = train_dir / "checkpoints" / "last" / "pretrained_model"
    assert (ckpt / "model.safetensors").exists()
    eval_dir = tmp_path / "eval"
    run([str(BIN / "lerobot-eval"), f"--policy.path={ckpt}", "--policy.device=cpu", "--env.type=mobilevla_quard",
         "--env.task=go_to", "--env.image_size=32", "--env.episode_length=15", "--eval.n_episodes=2",
         "--eval.batch_size=1", f"--output_dir={eval_dir}"], tmp_path)
    info = json.loads((eval_dir / "eval_info.json").read_text())
    overall = info["overall"]
    assert overall["n_episodes"] == 2 and 0.0 <= overall["pc_success"] <= 100.0
    videos = sorted((eval_dir / "videos").rglob("*.mp4"))
    assert len(videos) == 2 and all(v.stat().st_size > 0 for v in videos)
