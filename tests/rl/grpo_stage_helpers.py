"""Shared by the GRPO stage tests (test_stage.py, test_episodes.py, ...): a tiny expert LeRobotDataset from the MuJoCo world (real
frames, the generator's features, no CoT rows so SFT targets are the short canonical answers) and a tiny
SFT checkpoint trained on it in process (LeRobot's factories, the policy's own forward, LeRobot's layout)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from collections.abc import Callable
from pathlib import Path

import pytest
import torch
from cli_env import run_main

REPO_ID = "local/grpo_stage"
IMAGE_SIZE = 32
NUM_POINTS = 64


def write_expert_dataset(root: Path, seeds: tuple[int, ...] = (0, 1), frames: int = 12, task: str = "go_to") -> Path:
    """`len(seeds)` expert episodes of `task`, the first `frames` control steps each (plus the stop step)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_mobilevla.envs import MobileVLAEnv, expert_rollout
    from lerobot_mobilevla.envs.generate_dataset import dataset_features, expert_frame

    env = MobileVLAEnv(task=task, image_size=IMAGE_SIZE, num_points=NUM_POINTS)
    dataset = LeRobotDataset.create(REPO_ID, fps=10, features=dataset_features(env), root=root, use_videos=True)
    for seed in seeds:
        records = list(expert_rollout(env, seed))
        for rec in records[:frames] + records[-1:]:  # keep the final stop: both labels occur
            dataset.add_frame(expert_frame(rec, env.task_description))
        dataset.save_episode()
    dataset.finalize()
    env.close()
    return root


def train_sft(dataset_root: Path, out: Path, steps: int, lr: float = 3e-3, batch_size: int = 8, seed: int = 0,
              **config: object) -> Path:
    """A tiny `mobilevla_r1` (`config`: MobileVLAR1Config overrides) trained `steps` steps (AdamW) -> its
    `pretrained_model` directory."""
    from lerobot.policies.factory import make_policy, make_pre_post_processors
    from lerobot.utils.collate import lerobot_collate_fn

    from lerobot_mobilevla.policy.configuration_mobilevla_r1 import MobileVLAR1Config
    from lerobot_mobilevla.rl.stage import policy_dataset

    torch.manual_seed(seed)
    cfg = MobileVLAR1Config(device="cpu", push_to_hub=False, **config)
    dataset = policy_dataset(cfg, REPO_ID, dataset_root)  # with past frames when num_frames > 1
    policy = make_policy(cfg, ds_meta=dataset.meta)
    pre, post = make_pre_post_processors(cfg, dataset_stats=dataset.meta.stats)
    optimizer = torch.optim.AdamW(policy.get_optim_params(), lr=lr)
    generator = torch.Generator().manual_seed(seed)
    policy.train()
    for _ in range(steps):
        picked = torch.randint(0, len(dataset), (batch_size,), generator=generator).tolist()
        loss, _ = policy.forward(pre(lerobot_collate_fn([dataset[i] for i in picked])))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    out.mkdir(parents=True, exist_ok=True)
    policy.save_pretrained(out)
    pre.save_pretrained(out)
    post.save_pretrained(out)
    return out


def run_stage_cli(args: list[str]) -> subprocess.CompletedProcess:
    """`python -m lerobot_mobilevla.rl.stage ARGS`'s main, offline, in this process (`cli_env.run_main`); the paper
    preset's test and the two-process ones run the module in subprocesses."""
    from lerobot_mobilevla.rl.stage import main

    return run_main(main, args, "lerobot_mobilevla.rl.stage")


def stage_args(checkpoint: Path, out: Path, config: dict, dataset: Path | None = None) -> list[str]:
    """The stage CLI's arguments: `config` (`StageConfig` fields, nested as in a preset's "grpo" section) in a JSON
    file beside `out` (`--config_path`), the paths on the command line (the dataset's for the offline mode)."""
    path = Path(out).parent / f"{Path(out).name}_stage.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(config))
    args = [f"--config_path={path}", f"--policy_path={checkpoint}", f"--output_dir={out}"]
    if dataset is not None:
        args += [f"--offline.dataset_root={dataset}", f"--offline.repo_id={REPO_ID}"]
    return args


#: The world-mode CLI tests' GRPO settings: 3 responses, 2 steps, short completions, quiet.
WORLD_SMALL = {"num_generations": 3, "max_steps": 2, "max_completion_length": 40, "learning_rate": 1e-3, "log_every": 0,
               "progress": False}


def run_world_mode(checkpoint: Path, config: dict, tmp_path: Path) -> tuple[Path, list[dict]]:
    """The stage CLI in the episodes mode on `checkpoint` (`config`: StageConfig fields), into `tmp_path / "episodes"`.
    -> (its output dir, its grpo_log.jsonl records); fails the test with the CLI's stderr when it fails."""
    out = tmp_path / "episodes"
    done = run_stage_cli(stage_args(checkpoint, out, {"mode": "episodes", **config}))
    assert done.returncode == 0, done.stderr[-4000:]
    return out, [json.loads(line) for line in (out / "grpo_log.jsonl").read_text().splitlines()]


def reward_parts(records: list[dict], enabled: tuple[str, ...]) -> list[list[float]]:
    """Per log record, the `enabled` reward components; checks the steps run 1, 2, ... and each total is their sum."""
    assert [r["step"] for r in records] == list(range(1, len(records) + 1))
    parts = [[r[f"rewards/{name}_reward"] for name in enabled] for r in records]
    for r, p in zip(records, parts, strict=True):
        assert r["reward"] == pytest.approx(sum(p), abs=1e-5), r
    return parts


def _shared(tmp_path_factory, name: str, build: Callable[[Path], object]) -> Path:
    """A folder made once by `build(path)` for the whole run: imported fixtures are per module, and the two xdist
    workers share it too (their common base folder, under a file lock: the one that comes second waits for it)."""
    from filelock import FileLock

    base = tmp_path_factory.getbasetemp()
    if "PYTEST_XDIST_WORKER" in os.environ:
        base = base.parent  # each worker's own base lies in the run's
    path = base / "grpo_stage_shared" / name
    path.parent.mkdir(parents=True, exist_ok=True)
    with FileLock(f"{path}.lock"):
        if not (path / ".complete").is_file():
            shutil.rmtree(path, ignore_errors=True)  # a half-built one from a failed fixture
            build(path)
            (path / ".complete").touch()
    return path


@pytest.fixture(scope="session")
def expert_dataset(tmp_path_factory) -> Path:
    return _shared(tmp_path_factory, "ds", write_expert_dataset)


@pytest.fixture(scope="session")
def sft_checkpoint(expert_dataset, tmp_path_factory) -> Path:
    """SFT a little (60 steps): sampled completions are well formed about half the time."""
    return _shared(tmp_path_factory, "sft", lambda out: train_sft(expert_dataset, out, steps=60))
