"""research/oracle_reasoning.py on the shipped checkpoint in the real MuJoCo world: every mode runs and reports what
its JSON holds, the true-goal mode's completions state the env's true goal before the policy goes on, and the
true-stop mode draws again exactly the stops that would fail."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from cli_env import load_script, refusal, run_main

from lerobot_mobilevla.rl.stage_config import EpisodesConfig

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "research" / "oracle_reasoning.py"
CHECKPOINT = ROOT / "checkpoints" / "tiny_scenes_stop_sft"


@pytest.fixture(scope="module")
def oracle():
    return load_script(SCRIPT, "oracle_reasoning")


def test_every_mode_runs_in_closed_loop_and_reports_its_json(oracle, tmp_path):
    out = tmp_path / "oracle.json"
    done = run_main(oracle.main, [f"--policy-path={CHECKPOINT}", "--tasks=go_to", "--starts=1", "--copies=2",
                                  f"--json={out}"], "research/oracle_reasoning.py")
    assert done.returncode == 0, done.stderr[-3000:]
    figures = json.loads(out.read_text())["figures"]
    assert set(figures) == {"own", "true-goal", "goal-head", "true-stop"}
    for mode, rows in figures.items():
        row = rows["all"]
        assert row["episodes"] == 2 and 0.0 <= row["success"] <= 1.0 and row["success"] == rows["go_to"]["success"]
        assert row["failed_stops"] + row["time_outs"] <= 2
        assert f"| {mode} | {rows['go_to']['success']:.3f} |" in done.stdout


@pytest.mark.parametrize("mode", ["true-goal", "goal-head"])
def test_restated_completions_state_the_modes_goal_then_the_policys_own_answer(oracle, mode):
    from lerobot_mobilevla import cot
    from lerobot_mobilevla.envs.cot_text import stated_goal
    from lerobot_mobilevla.rl.episodes import EpisodeStart, EpisodeWorld
    from lerobot_mobilevla.rl.grpo import GRPOConfig
    from lerobot_mobilevla.rl.policy_bridge import load_checkpoint

    policy, pre, _ = load_checkpoint(CHECKPOINT)
    policy.eval()
    cfg = GRPOConfig(num_generations=2, temperature=0.7, max_completion_length=policy.config.max_new_tokens, progress=False)
    world = EpisodeWorld(policy, pre, EpisodesConfig(task="go_avoid", max_decisions=1), seed=0)
    goal = oracle.env_truth if mode == "true-goal" else oracle.goal_head_reading(policy)
    given: list[tuple[float, float]] = []

    def recording(envs, groups):  # the goal each row is given, at the moment of the decision
        values = goal(envs, groups)
        given.extend(values)
        return values

    episodes = world.run_episodes(policy.model, policy.tokenizer, [EpisodeStart("go_avoid", 10001)], cfg,
                                  sample=oracle.restated_goal_sampler(policy, cfg, recording))
    world.close()
    assert len(given) == 2 and all(len(e.decisions) == 1 for e in episodes)
    if mode == "true-goal":  # the goal point 3-6 m ahead at the start of a Go avoid episode
        assert all(2.0 < distance < 8.0 for distance, _ in given)
    for (distance, bearing), episode in zip(given, episodes, strict=True):
        text = episode.decisions[0].completion
        stated = stated_goal(text)
        assert stated is not None and stated[0] == pytest.approx(distance, abs=0.05 + 1e-9)
        assert stated[1] == (0.0 if abs(bearing) < 5 else pytest.approx(bearing, abs=0.5 + 1e-9))
        assert cot.parse_completion(text, policy.config.actions, policy.config.limits).ok  # the policy's answer after it
        decoded = policy.tokenizer.decode(episode.decisions[0].completion_ids.tolist(), skip_special_tokens=True)
        assert decoded == text  # the kept ids are the text's own


def test_refuses_an_unknown_mode(oracle, capsys):
    assert "unknown ['oracle']" in refusal(oracle.main, [f"--policy-path={CHECKPOINT}", "--modes", "oracle"], capsys)


def test_the_stops_vetoed_are_those_that_would_fail(oracle):
    from lerobot_mobilevla.cot import format_completion
    from lerobot_mobilevla.envs import MobileVLAEnv, expert_rollout
    from lerobot_mobilevla.policy.configuration_mobilevla_r1 import MobileVLAR1Config

    config = MobileVLAR1Config()
    start, reached = MobileVLAEnv(task="go_to", image_size=32), MobileVLAEnv(task="go_to", image_size=32)
    start.reset(seed=10000)
    records = list(expert_rollout(reached, 10000))  # ends with the expert's successful stop, the body at the goal
    assert records[-1].info["is_success"] and reached.success_if_stopped() and not start.success_if_stopped()
    stop, move = format_completion("", 0, 0, 0, "stop"), format_completion("", 0.5, 0, 0, "move")
    completions = [stop, move, "no answer at all", stop, move]
    assert oracle.failing_stops(completions, [start, start, start, reached, reached], config) == [0, 2]
    start.close()
    reached.close()
