"""Online GRPO: groups of rollouts from the same seeded start in the real MuJoCo world (go_to), rewarded by
success and progress with the format reward kept; the stage CLI's `--mode online` runs and saves."""

from __future__ import annotations

import json

import numpy as np
import pytest
from grpo_stage_helpers import WORLD_SMALL, expert_dataset, run_stage_cli, reward_parts, run_world_mode, sft_checkpoint  # noqa: F401

from lerobot_mobilevla import cot
from lerobot_mobilevla.rl.rollouts import ONLINE_REWARD_FUNCTIONS, OnlineSettings, RolloutWorld


@pytest.fixture
def world(sft_checkpoint):
    from lerobot_mobilevla.rl.policy_bridge import load_for_grpo

    policy, pre, _ = load_for_grpo(sft_checkpoint)
    w = RolloutWorld(policy, pre, OnlineSettings(task="go_to", hold_steps=4, seed=3))
    yield w
    w.close()


def test_rollouts_from_one_start_are_reproducible_and_measure_progress(world):
    start, obs = world.make_start(seed=5)
    assert start.instruction == world.env.episode.instruction and start.step >= 0
    # the start's expert step depends on (world seed, episode seed) only: after other draws (a resumed run)
    # episode 5 starts at the same step
    world.make_start(seed=6)
    assert world.make_start(seed=5)[0].step == start.step
    batch = world.prompt_batch([start], [obs])
    assert batch.model_inputs["input_ids"].shape[0] == 1 and batch.reward_columns["start"] == [start]
    assert batch.model_inputs["pixel_values"].shape[:3] == (1, 1, 3)

    # restoring the start is exact: the same command from it gives the same outcome
    forward = cot.format_completion("", 0.8, 0.0, 0.0, "move")
    assert world.rollout(start, forward) == world.rollout(start, forward)
    # towards or away from the goal: the expert's own next heading vs. reversing it
    world.restore(start)
    goal = world.env.episode.goal_xy - world.env.world.pose[:2]
    yaw = world.env.world.pose[2]
    ahead = np.array([np.cos(yaw), np.sin(yaw)]) @ goal  # goal distance along the body's heading
    sign = 1.0 if ahead >= 0 else -1.0
    towards = world.rollout(start, cot.format_completion("", sign * 0.8, 0.0, 0.0, "move"))
    away = world.rollout(start, cot.format_completion("", -sign * 0.8, 0.0, 0.0, "move"))
    assert -1.0 <= away.progress < towards.progress <= 1.0
    # "stop" ends the episode (success is the task's verdict); an unparsable text is executed as stop
    stop = world.rollout(start, cot.format_completion("", 0.0, 0.0, 0.0, "stop"))
    assert stop.ended and stop.success in (0.0, 1.0)
    assert world.rollout(start, "no answer here") == stop


def test_group_rewards_read_the_rollout_columns(world):
    from lerobot_mobilevla.rl.grpo import GRPOConfig, score_completions
    from lerobot_mobilevla.rl.policy_bridge import bound_rewards

    cfg = GRPOConfig(num_generations=3, samples_per_step=2, max_completion_length=40, progress=False)
    groups = world.generate_fn(world.policy.model, world.policy.tokenizer, next(world.start_source(2)), cfg)
    assert len(groups.completions) == 6 and len(groups.reward_columns["progress"]) == 6
    starts = groups.reward_columns["start"]
    assert starts[0] is starts[2] and starts[3] is starts[5] and starts[0].seed != starts[3].seed  # groups share a start
    rewards = score_completions(bound_rewards(ONLINE_REWARD_FUNCTIONS, list(ONLINE_REWARD_FUNCTIONS), world.policy), groups)
    assert rewards.shape == (6, 3)
    assert rewards[:, 0].tolist() == groups.reward_columns["success"]
    assert rewards[:, 1].tolist() == pytest.approx(groups.reward_columns["progress"])
    assert set(rewards[:, 2].tolist()) <= {0.0, 1.0}


def test_stage_cli_online_mode_runs_and_saves(sft_checkpoint, tmp_path):
    config = {**WORLD_SMALL, "samples_per_step": 2, "rewards": ["progress", "format"], "online": {"task": "go_to", "hold_steps": 3}}
    out, records = run_world_mode(sft_checkpoint, "online", config, tmp_path)
    assert len(records) == 2
    reward_parts(records, ("progress", "format"))  # success logged, switched off
    for r in records:
        assert -1.0 <= r["rewards/progress_reward"] <= 1.0 and 0.0 <= r["rewards/success_reward"] <= 1.0
    summary = json.loads((out / "grpo_summary.json").read_text())
    assert summary["mode"] == "online" and summary["rewards_enabled"] == ["progress", "format"]
    assert (out / "pretrained_model" / "model.safetensors").is_file()


def test_starts_take_the_tasks_in_turn_and_restore_their_own_scene(sft_checkpoint):
    from lerobot_mobilevla.rl.policy_bridge import load_for_grpo

    with pytest.raises(ValueError, match="valid tasks"):
        OnlineSettings(task="go_to,swim")
    policy, pre, _ = load_for_grpo(sft_checkpoint)
    w = RolloutWorld(policy, pre, OnlineSettings(task="go_to,crawl", hold_steps=3, seed=3))
    try:
        starts = next(w.start_source(3)).reward_columns["start"]
        assert [s.task for s in starts] == ["go_to", "crawl", "go_to"]
        assert starts[1].instruction.startswith("crawl under the bar")
        forward = cot.format_completion("", 0.6, 0.0, 0.2, "move")
        first = w.rollout(starts[0], forward)
        w.rollout(starts[1], forward)  # the other task's env and scene in between
        assert w.rollout(starts[0], forward) == first
        assert w.env is w.task_env("go_to") and w.env.episode.seed == starts[0].seed
    finally:
        w.close()


def test_trace_episode_script_follows_a_checkpoint_through_an_episode(sft_checkpoint, tmp_path):
    import re
    import subprocess
    import sys
    from pathlib import Path

    from cli_env import cli_env

    script = Path(__file__).resolve().parents[2] / "scripts" / "trace_episode.py"
    done = subprocess.run([sys.executable, str(script), f"--policy-path={sft_checkpoint}", "--task=go_to", "--seeds=10000",
                           "--every=20", "--n-action-steps=10"], capture_output=True, text=True, timeout=240,
                          env=cli_env(tmp_path))
    assert done.returncode == 0, done.stderr[-3000:]
    assert "seed 10000: 'go to the" in done.stdout
    distances = [float(d) for d in re.findall(r"d=\s*([0-9.]+) m", done.stdout)]
    end = re.search(r"end after (\d+) steps: closest ([0-9.]+) m, final ([0-9.]+) m, called stop: (True|False)", done.stdout)
    assert end and distances, done.stdout[-2000:]
    steps, closest, final = int(end[1]), float(end[2]), float(end[3])
    assert 1 <= steps <= 200 and closest <= min(distances) + 1e-2 and final == pytest.approx(distances[-1], abs=1e-2)
    assert (end[4] == "True") == (steps < 200)  # only a stop ends go_to before its 20 s limit
