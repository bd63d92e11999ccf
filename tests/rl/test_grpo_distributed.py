"""GRPO under Accelerate on CPU (two processes, gloo): one step's update on fixed groups equals the one-process
update (`grpo_one_step.py`), and the stage CLI under `accelerate launch` trains, resumes and logs to W&B (offline)
from rank 0 alone."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest
import torch
from cli_env import accelerate_launch, cli_env
from grpo_stage_helpers import stage_args
from safetensors.torch import load_file

HERE = Path(__file__).resolve().parent
#: DDP's bucketed all-reduce sums in another order than one process's backward: the adapters agree to ~1e-6
#: (measured 4e-7) after a step that moves them by up to 0.1 (lr 5e-2, 2 iterations).
ADAPTER_TOLERANCE = 1e-5


def launch(args: list[str], tmp_path: Path, env: dict | None = None, timeout: int = 240) -> subprocess.CompletedProcess:
    """`accelerate launch --multi_gpu --num_processes 2 ARGS` (on CPU: torchrun + gloo)."""
    done = subprocess.run([*accelerate_launch(2), *args], capture_output=True, text=True, timeout=timeout, env={**cli_env(tmp_path), **(env or {})})
    assert done.returncode == 0, (done.stdout[-2000:], done.stderr[-4000:])
    return done


@pytest.mark.e2e
def test_two_process_step_equals_the_one_process_step_on_the_same_groups(tmp_path):
    from grpo_one_step import one_step

    from lerobot_mobilevla.rl.distributed import SingleProcess

    torch.set_num_threads(1)
    adapter, record = one_step(SingleProcess())
    launch([str(HERE / "grpo_one_step.py"), str(tmp_path / "two.safetensors")], tmp_path)
    two, two_record = load_file(tmp_path / "two.safetensors"), json.loads((tmp_path / "two.json").read_text())
    assert two_record["world_size"] == 2
    assert adapter.keys() == two.keys()
    moved = max(value.abs().max().item() for key, value in adapter.items() if "lora_B" in key)  # lora_B starts at 0
    gap = max((adapter[key] - two[key]).abs().max().item() for key in adapter)
    assert moved > 1e-2 and gap < ADAPTER_TOLERANCE, (moved, gap)
    for key in ("reward", "reward_std", "kl", "clip_ratio", "loss", "grad_norm", "completion_length", "loss_length"):
        assert two_record[key] == pytest.approx(record[key], rel=1e-5, abs=1e-7), key


@pytest.mark.e2e
def test_stage_under_two_processes_resumes_and_rank_0_alone_writes_and_logs_to_wandb(sft_checkpoint, expert_dataset, tmp_path):
    out = tmp_path / "grpo"
    config = {"num_generations": 2, "samples_per_step": 2, "max_completion_length": 16, "learning_rate": 1e-2,
              "save_steps": 1, "log_every": 0, "max_steps": 1}

    def stage(max_steps: int) -> subprocess.CompletedProcess:
        return launch(["-m", "lerobot_mobilevla.rl.stage", *stage_args(sft_checkpoint, out, {"grpo": {**config, "max_steps": max_steps}},
                                                                         expert_dataset), "--wandb=true"],
                      tmp_path, env={"WANDB_MODE": "offline"})

    stage(1)
    resumed = stage(2)  # a finished run given more steps continues after its last saved step
    assert "resuming GRPO after step 1" in resumed.stdout + resumed.stderr
    assert resumed.stdout.count("GRPO 2 steps in") == 1  # rank 0 alone reports
    records = [json.loads(line) for line in (out / "grpo_log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records] == [1, 2]  # one line per step: rank 0 alone writes
    assert json.loads((out / "grpo_progress.json").read_text())["step"] == 2
    assert json.loads((out / "grpo_summary.json").read_text())["steps"] == 2
    assert (out / "pretrained_model" / "model.safetensors").is_file()
    runs = sorted((out / "wandb").glob("offline-run-*"))
    assert runs and all(len(list(run.glob("*.wandb"))) == 1 for run in runs), runs
    history = b"".join(run.joinpath(next(run.glob("*.wandb")).name).read_bytes() for run in runs)
    for key in ("grpo/rewards/movement_reward", "grpo/kl", "grpo/clip_ratio", "grpo/completion_length",
                "grpo/frac_reward_zero_std"):
        assert key.encode() in history, key


def test_groups_that_the_processes_do_not_divide_are_refused_with_the_numbers():
    from lerobot_mobilevla.rl.distributed import SingleProcess, share_bounds

    ranks = SingleProcess()
    ranks.rank, ranks.world_size = 3, 4
    assert share_bounds(8, ranks) == slice(6, 8)
    ranks.world_size = 8
    with pytest.raises(ValueError, match="samples_per_step=5: expected a multiple of the 8 processes"):
        share_bounds(5, ranks)  # the paper's 5 groups per step on 8 GPUs
