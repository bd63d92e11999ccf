"""Visited-state GRPO: prompts at the states the policy itself reaches in the real MuJoCo world, each
labelled with the scripted expert's command there, scored by the paper's rewards; `--mode visited` and
`--mode mixed` (offline and visited steps in turn) run."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from cli_env import refusal
from grpo_stage_helpers import WORLD_SMALL, REPO_ID, expert_dataset, run_stage_cli, reward_parts, run_world_mode, sft_checkpoint  # noqa: F401

from lerobot_mobilevla.rl.stage import main as stage_main
from lerobot_mobilevla.rl.visited import VisitedSettings, VisitedState, VisitedStateSource, draw_states


@pytest.fixture
def source(sft_checkpoint):
    from lerobot_mobilevla.rl.policy_bridge import load_for_grpo

    policy, pre, _ = load_for_grpo(sft_checkpoint)
    settings = VisitedSettings(task="go_to,crawl,go_to", hold_steps=3, seed=7, max_decisions=4, starts_per_episode=4)
    s = VisitedStateSource(policy, pre, settings, samples_per_step=3)
    yield s
    s.close()


def test_a_round_runs_the_policy_and_labels_its_states_with_the_expert(source):
    from lerobot_mobilevla.envs import expert_rollout

    states = source.run_round()
    log = source.rounds_log[-1]
    assert log["episodes"] == 3 and 3 <= log["decisions"] <= 12
    assert 0 <= log["target_out_of_view"] <= log["decisions"]
    # each slot: its own task and seed; every decision state drawn (starts_per_episode = max_decisions),
    # consecutive from the episode's start
    by_seed = {}
    for state in states:
        by_seed.setdefault(state.seed, []).append(state)
    assert sorted(by_seed) == [7, 8, 9] and len(states) == log["decisions"]
    assert {s.task for s in by_seed[7]} == {"go_to"} and {s.task for s in by_seed[8]} == {"crawl"}
    for group in by_seed.values():
        assert sorted(s.decision for s in group) == list(range(len(group)))
    # two go_to slots in one round ran in two envs of their own
    assert ("go_to", 0) in source.env_pool.envs and ("go_to", 1) in source.env_pool.envs
    assert source.env_pool.envs[("go_to", 0)] is not source.env_pool.envs[("go_to", 1)]
    # at decision 0 the body is where the episode starts, so the label is the expert's own first command
    first = next(expert_rollout(source.env_pool.take(["go_to"])[0], 7))
    start = next(s for s in by_seed[7] if s.decision == 0)
    np.testing.assert_allclose(start.expert_command, first.action, atol=1e-6)
    np.testing.assert_array_equal(start.observation["pixels"]["rgb"], first.observation["pixels"]["rgb"])
    # an episode shorter than max_decisions ended: by the policy's stop or its time limit
    assert log["policy_stops"] <= sum(len(g) < 4 for g in by_seed.values())
    # the state whose stop ended an episode is marked: its last decision, one per stopped episode
    ended = [s for s in states if s.ended_by_stop]
    assert len(ended) == log["policy_stops"] == log["drawn_policy_stops"] and log["drawn"] == len(states)
    assert all(s.decision == max(t.decision for t in by_seed[s.seed]) for s in ended)
    assert all(int(s.policy_command[3]) == source.policy.config.actions.index("stop") for s in ended)
    # each state keeps the true goal geometry and the reasoning its command was parsed from
    env = source.env_pool.take(["go_to"])[0]
    env.reset(seed=7)
    assert start.goal_distance == pytest.approx(env.goal_distance()) and start.goal_bearing_deg == pytest.approx(env.goal_bearing_deg())
    assert all(np.isfinite(s.goal_distance) and -180 <= s.goal_bearing_deg <= 180 for s in states)
    from lerobot_mobilevla import cot

    for s in states:
        parsed = cot.parse_completion(s.reasoning, source.policy.config.actions, source.policy.config.limits)
        if parsed.ok:  # a text that never parsed was sent as the contract's safe stop
            np.testing.assert_allclose(parsed.as_vector(), s.policy_command, atol=1e-6)
    assert all(isinstance(s.reasoning, str) and s.reasoning for s in states)
    # the prompts carry the paper's reward columns
    batch = source.prompt_batch(states[:2])
    assert batch.model_inputs["input_ids"].shape[0] == 2
    assert [len(v) for v in batch.reward_columns["velocity"]] == [3, 3]
    assert all(label in source.policy.config.actions for label in batch.reward_columns["action"])


def _state(decision: int, action_id: int, ended_by_stop: bool = False) -> VisitedState:
    return VisitedState({}, "go", np.array([0.0, 0.0, 0.0, action_id], dtype=np.float32), "go_to", 0, decision,
                        ended_by_stop=ended_by_stop)


def test_deciding_states_first_draws_the_ending_stop_then_the_stop_labels_then_the_rest():
    stop, move = 0, 1
    # decisions 0-5 move, 6 and 7 labelled stop (the policy walked on), 8 its failed stop (labelled move)
    states = [_state(d, move) for d in range(6)] + [_state(6, stop), _state(7, stop), _state(8, move, True)]
    for seed in range(20):
        drawn = draw_states(states, 4, stop, True, np.random.default_rng(seed))
        assert [s.decision for s in drawn[:3]] in ([8, 6, 7], [8, 7, 6])
        assert drawn[3].decision < 6 and len({s.decision for s in drawn}) == 4
    assert [s.decision for s in draw_states(states, 2, stop, True, np.random.default_rng(0))][0] == 8
    # at random the deciding states are drawn about as often as any other (4 of 9 states each draw)
    counts = np.zeros(9)
    for seed in range(900):
        for s in draw_states(states, 4, stop, False, np.random.default_rng(seed)):
            counts[s.decision] += 1
    assert counts.sum() == 3600 and np.all(np.abs(counts / 900 - 4 / 9) < 0.08), counts
    # an episode with fewer states than asked gives them all, once each
    assert sorted(s.decision for s in draw_states(states[:3], 4, stop, True, np.random.default_rng(0))) == [0, 1, 2]


def test_the_label_is_stop_where_stopping_succeeds_else_the_replanned_expert(source):
    from lerobot_mobilevla.envs import expert_rollout
    from lerobot_mobilevla.envs.expert import ScriptedExpert
    from lerobot_mobilevla.rl.visited import expert_label

    env = source.env_pool.take(["go_to"])[0]
    records = list(expert_rollout(env, 4, with_snapshots=True))
    actions, limits = source.policy.config.actions, source.policy.config.limits
    stop_id = actions.index("stop")
    # the last frames before the expert's own stop: stopping there already succeeds -> stop
    env.restore(records[-2].snapshot)
    assert env.success_if_stopped()
    label = expert_label(env, ScriptedExpert(env.episode, env.world), actions, limits)
    assert label.tolist() == [0.0, 0.0, 0.0, float(stop_id)]
    # at the start: the expert's own first command
    env.restore(records[0].snapshot)
    label = expert_label(env, ScriptedExpert(env.episode, env.world), actions, limits)
    np.testing.assert_allclose(label, records[0].action, atol=1e-6)
    assert int(label[3]) != stop_id


def test_settings_are_checked():
    with pytest.raises(ValueError, match="max_decisions=0"):
        VisitedSettings(max_decisions=0)
    with pytest.raises(ValueError, match="starts_per_episode=0"):
        VisitedSettings(starts_per_episode=0)
    with pytest.raises(ValueError, match="valid tasks"):
        VisitedSettings(task="go_to,swim")


def test_stage_cli_visited_mode_runs_and_saves(sft_checkpoint, tmp_path):
    config = {**WORLD_SMALL, "samples_per_step": 2, "online": {"task": "go_to", "hold_steps": 3, "max_decisions": 3, "starts_per_episode": 1}}
    out, records = run_world_mode(sft_checkpoint, "visited", config, tmp_path)
    assert len(records) == 2
    for movement, action, format_ in reward_parts(records, ("movement", "action", "format")):
        assert -1.0 <= movement <= 1.0 and 0.0 <= action <= 1.0 and 0.0 <= format_ <= 1.0
    # the stated-geometry rewards are computed and logged, and off unless named
    assert all(0.0 <= r["rewards/stated_distance_reward"] <= 1.0 and 0.0 <= r["rewards/stated_bearing_reward"] <= 1.0
               for r in records)
    summary = json.loads((out / "grpo_summary.json").read_text())
    assert summary["mode"] == "visited" and summary["rewards_enabled"] == ["movement", "action", "format"]
    assert (out / "pretrained_model" / "model.safetensors").is_file()
    rounds = [json.loads(line) for line in (out / "visited_rounds.jsonl").read_text().splitlines()]
    assert [r["round"] for r in rounds] == [1, 2]  # one state per episode and 2 per step: a round per step
    assert all(r["episodes"] == 2 and 2 <= r["decisions"] <= 6 and 0 <= r["successes"] <= r["episodes"] for r in rounds)


def test_stated_geometry_rewards_score_the_reasoning_against_the_true_goal():
    import math

    from lerobot_mobilevla.rl.stage import parse_stage_config
    from lerobot_mobilevla.rl.visited import stated_bearing_reward, stated_distance_reward

    def text(sentence):
        return f"<think>I am heading for the red ball. {sentence} So I move forward at 0.30 m/s.</think><answer>[0.3, 0.0, 0.0, move]</answer>"

    completions = [text("The goal point is 2.4 m away, 20 degrees to my left."),  # distance right, bearing 10 degrees off
                   text("My goal lies straight ahead, 0.4 m from me."),  # 2 m short; true bearing 3 deg counts as ahead
                   [{"role": "assistant", "content": text("The goal point is 3.4 m away, 170 degrees to my right.")}],
                   text("No geometry at all.")]
    distance = stated_distance_reward(None, completions, goal_distance=[2.4, 2.4, 2.4, 2.4])
    assert distance == pytest.approx([1.0, math.exp(-2.0), math.exp(-1.0), 0.0])
    bearing = stated_bearing_reward(None, completions, goal_bearing_deg=[30.0, 3.0, 170.0, 0.0])
    # the third: -170 against +170 is 20 degrees apart across the back
    assert bearing == pytest.approx([math.exp(-10 / 30), 1.0, math.exp(-20 / 30), 0.0])
    settings = parse_stage_config({"rewards": ["stated_distance", "format"]}, mode="visited")
    assert [n for n, on in zip(settings.reward_names, settings.grpo.reward_switches) if on] == ["format", "stated_distance"]
    assert settings.reward_names[-2:] == ("stated_distance", "stated_bearing")
    with pytest.raises(ValueError, match="stated_distance"):  # the offline frames carry no true geometry per state
        parse_stage_config({"rewards": ["stated_distance"]}, mode="offline")


def test_interleaved_source_takes_the_sources_in_turn():
    from lerobot_mobilevla.rl.grpo import InterleavedSource

    def counting(name):
        def batches():
            k = 0
            while True:
                k += 1
                yield f"{name}{k}"
        return batches()

    taken = iter(InterleavedSource(counting("offline"), counting("visited")))
    assert [next(taken) for _ in range(5)] == ["offline1", "visited1", "offline2", "visited2", "offline3"]
    with pytest.raises(ValueError, match="at least 2 sources"):
        InterleavedSource(counting("offline"))


def test_stage_cli_mixed_mode_takes_offline_and_visited_steps_in_turn(sft_checkpoint, expert_dataset, tmp_path, capsys):
    out = tmp_path / "mixed"
    config = {"num_generations": 3, "samples_per_step": 2, "max_steps": 3, "max_completion_length": 40,
              "learning_rate": 1e-3, "log_every": 0, "progress": False,
              "online": {"task": "go_to", "hold_steps": 3, "max_decisions": 3, "starts_per_episode": 1}}
    args = [f"--policy-path={sft_checkpoint}", f"--output-dir={out}", "--mode=mixed", f"--config-json={json.dumps(config)}"]
    assert "--mode mixed needs --dataset-root and --repo-id" in refusal(stage_main, args, capsys)
    done = run_stage_cli([*args, f"--dataset-root={expert_dataset}", f"--repo-id={REPO_ID}"], tmp_path)
    assert done.returncode == 0, done.stderr[-4000:]
    assert [json.loads(line)["step"] for line in (out / "grpo_log.jsonl").read_text().splitlines()] == [1, 2, 3]
    # steps 1 and 3 from the dataset's frames, step 2 from one round of the policy's own episodes
    rounds = [json.loads(line) for line in (out / "visited_rounds.jsonl").read_text().splitlines()]
    assert [r["round"] for r in rounds] == [1] and rounds[0]["episodes"] == 2
    summary = json.loads((out / "grpo_summary.json").read_text())
    assert summary["mode"] == "mixed" and summary["steps"] == 3
    assert (out / "pretrained_model" / "model.safetensors").is_file()


def test_visited_diagnosis_splits_the_movement_reward_by_whether_the_target_is_in_view():
    from lerobot_mobilevla.rl.visited import VisitedState

    from pathlib import Path

    from cli_env import load_script

    diagnosis = load_script(Path(__file__).resolve().parents[2] / "scripts" / "visited_diagnosis.py", "visited_diagnosis")

    def state(task, in_view, policy, expert):
        return VisitedState({}, "go", np.array(expert, dtype=np.float32), task, 0, 0, in_view, np.array(policy, dtype=np.float32))

    table = diagnosis.summarize([
        state("go_to", True, [0.5, 0, 0.2, 0], [0.5, 0, 0.2, 0]),  # the same command: R_m 1, action agrees
        state("go_to", False, [0.0, 0, 1.0, 0], [0.0, 0, -1.0, 0]),  # turning the wrong way: R_m -1
        state("crawl", True, [0.3, 0, 0, 2], [0.0, 0, 0, 1]),  # moving where the expert stops: R_m 0, action wrong
    ])
    assert table["go_to"] == {"decisions": 2, "out_of_view": 0.5, "movement_in_view": 1.0, "movement_out_of_view": -1.0,
                              "action_agrees": 1.0}
    assert table["crawl"]["movement_out_of_view"] is None and table["crawl"]["action_agrees"] == 0.0
    assert table["all"]["decisions"] == 3 and table["all"]["movement_in_view"] == pytest.approx(0.5)
    assert "| go_to | 2 | 0.50 | 1.00 | -1.00 | 1.00 |" in diagnosis.markdown(table)


def test_visited_diagnosis_reads_the_stated_goal_against_the_true_one_at_stops():
    from pathlib import Path

    from cli_env import load_script

    diagnosis = load_script(Path(__file__).resolve().parents[2] / "scripts" / "visited_diagnosis.py", "visited_diagnosis")
    stop, move = 1, 0

    def state(true_m, stated, policy_id, expert_id, ended=False, in_view=True):
        text = "no geometry here" if stated is None else f"<think>The goal point is {stated:.1f} m away, straight ahead.</think>"
        return VisitedState({}, "go", np.array([0, 0, 0, expert_id], dtype=np.float32), "go_to", 0, 0, in_view,
                            policy_command=np.array([0, 0, 0, policy_id], dtype=np.float32), ended_by_stop=ended,
                            goal_distance=true_m, goal_bearing_deg=8.0, reasoning=text)

    table = diagnosis.stated_geometry([
        state(3.0, 2.0, move, move),  # far: error 1.0
        state(2.5, 0.5, stop, move, ended=True, in_view=False),  # a failed stop, target out of view, that thinks it is 0.5 m away: far error 2.0
        state(0.6, 0.4, stop, stop, ended=True),  # a successful stop: near error 0.2
        state(0.8, None, move, stop),  # stop-labelled, the policy moved on; no stated goal
    ], stop)["go_to"]
    assert table["stated_share"] == 0.75 and table["distance_error_near"] == pytest.approx(0.2)
    assert table["distance_error_far"] == pytest.approx(1.5) and table["bearing_error"] == pytest.approx(8.0)
    assert (table["failed_stops"], table["failed_in_view"], table["failed_true"], table["failed_stated"]) == (1, 0.0, 2.5, 0.5)
    assert (table["successful_stops"], table["successful_true"], table["successful_stated"]) == (1, 0.6, 0.4)
    assert table["stop_labelled"] == 2 and table["stopped_where_labelled"] == 0.5
    assert "| go_to | 0.75 | 0.20 | 1.50 | 8.00 | 1 / 0.00 / 2.50 / 0.50 | 1 / 0.60 / 0.40 | 2 / 0.50 |" in diagnosis.stated_markdown(
        {"go_to": table, "all": table})


def test_visited_diagnosis_cli_on_a_checkpoint(sft_checkpoint, tmp_path, capsys):
    import subprocess
    import sys
    from pathlib import Path

    from cli_env import cli_env, load_script

    out = tmp_path / "diagnosis.json"
    script = Path(__file__).resolve().parents[2] / "scripts" / "visited_diagnosis.py"
    done = subprocess.run([sys.executable, str(script), f"--policy-path={sft_checkpoint}", "--rounds=1", "--episodes-per-round=2",
                           "--max-decisions=3", "--hold-steps=3", "--task=go_to,crawl", f"--json={out}"],
                          capture_output=True, text=True, env=cli_env(tmp_path), timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    result = json.loads(out.read_text())
    table = result["table"]
    assert set(table) == {"go_to", "crawl", "all"} and result["episodes"] == 2
    assert table["all"]["decisions"] == table["go_to"]["decisions"] + table["crawl"]["decisions"]
    assert 2 <= table["all"]["decisions"] <= 6 and 0.0 <= table["all"]["out_of_view"] <= 1.0
    assert "| all |" in done.stdout and 0.0 <= result["expert_out_of_view"] <= 1.0
    stated = result["stated_geometry"]["all"]
    assert stated["decisions"] == table["all"]["decisions"] and 0.0 <= stated["stated_share"] <= 1.0
    diagnosis_main = load_script(script, "visited_diagnosis").main
    assert "not a pretrained_model directory" in refusal(diagnosis_main, [f"--policy-path={tmp_path}"], capsys)


def test_only_target_in_view_draws_prompts_where_the_frame_shows_the_target(sft_checkpoint):
    from lerobot_mobilevla.rl.policy_bridge import load_for_grpo

    policy, pre, _ = load_for_grpo(sft_checkpoint)
    # go_to seed 10001 starts with its target outside the 90-degree view
    settings = VisitedSettings(task="go_to,unload", hold_steps=3, seed=10001, max_decisions=6, starts_per_episode=6,
                               only_target_in_view=True)
    source = VisitedStateSource(policy, pre, settings, samples_per_step=2)
    states = source.run_round()
    source.close()
    log = source.rounds_log[-1]
    assert all(state.target_in_view for state in states)
    assert log["target_out_of_view"] > 0, log  # the filter had something to leave out
    assert len(states) == log["decisions"] - log["target_out_of_view"]  # every in-view state drawn, no other


def test_rollout_temperature_samples_the_policys_own_decisions_and_leaves_its_config(sft_checkpoint):
    from lerobot_mobilevla.rl.policy_bridge import load_for_grpo

    policy, pre, _ = load_for_grpo(sft_checkpoint)
    assert policy.config.do_sample is False  # the checkpoint decodes greedily
    texts = {}
    for temperature in (None, 1.0):
        settings = VisitedSettings(task="go_to", hold_steps=3, seed=7, max_decisions=3, rollout_temperature=temperature)
        source = VisitedStateSource(policy, pre, settings, samples_per_step=1)
        observation = source.env_pool.take(["go_to"])[0].reset(seed=7)[0]
        commands = source.decide([observation] * 8, ["go to the red ball"] * 8)
        source.close()
        assert commands.shape == (8, 4) and np.isfinite(commands).all()
        texts[temperature] = list(policy.last_reasoning)  # the 8 completions the commands were parsed from
        assert policy.config.do_sample is False and policy.config.temperature == 1.0  # untouched
    assert len(set(texts[None])) == 1  # greedy: one completion for 8 copies of a state
    assert len(set(texts[1.0])) > 1  # sampled: the copies' completions differ (their commands may still agree)
    with pytest.raises(ValueError, match="rollout_temperature=0"):
        VisitedSettings(rollout_temperature=0)


def test_a_policy_with_past_frames_reads_them_at_its_visited_states(sft_checkpoint):
    """num_frames=2, frame_stride=3, a decision every 3 control steps: at decision k the policy reads the frames
    of decisions k-1 and k (the start frame twice at decision 0), and the prompts carry the same frames."""
    from lerobot_mobilevla.rl.policy_bridge import load_for_grpo

    policy, pre, _ = load_for_grpo(sft_checkpoint)
    policy.config.num_frames, policy.config.frame_stride = 2, 3  # as `--policy.path=<ckpt> --policy.num_frames=2` does
    settings = VisitedSettings(task="go_to", hold_steps=3, seed=7, max_decisions=3, starts_per_episode=3)
    source = VisitedStateSource(policy, pre, settings, samples_per_step=1)
    states = sorted(source.run_round(), key=lambda state: state.decision)
    source.close()
    assert len(states) >= 2, "the episode must run past its first decision for this check"
    rgb = [state.observation["pixels"]["rgb"] for state in states]
    assert states[0].past_rgb.shape == (2, *rgb[0].shape)
    np.testing.assert_array_equal(states[0].past_rgb, np.stack([rgb[0], rgb[0]]))
    for k in range(1, len(states)):
        np.testing.assert_array_equal(states[k].past_rgb, np.stack([rgb[k - 1], rgb[k]]))
    assert not np.array_equal(rgb[0], rgb[1])  # the body moved: two different frames
    batch = source.prompt_batch(states)
    frames = batch.model_inputs["pixel_values"]
    assert frames.shape[:3] == (len(states), 2, 3)
    assert torch.equal(frames[0, 0], frames[0, 1]) and not torch.equal(frames[1, 0], frames[1, 1])
    assert torch.equal(frames[1, 0], frames[0, 1])  # decision 1's older frame is decision 0's current one
