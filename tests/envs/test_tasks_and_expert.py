"""QUARD tasks and VLN apartments: deterministic per seed, clear errors, and the expert solves them."""

import numpy as np
import pytest

from lerobot_mobilevla.cot import DEFAULT_ACTIONS, verify_completion
from lerobot_mobilevla.envs import QUARD_TASKS, MobileVLAEnv, TurnPerturbation, expert_rollout, make_episode
from lerobot_mobilevla.envs.cot_text import CoTRecorder
from lerobot_mobilevla.envs.expert import MAX_YAW_RATE


def test_episodes_are_deterministic_per_seed():
    for task in QUARD_TASKS:
        a, b, c = make_episode("quard", task, 7), make_episode("quard", task, 7), make_episode("quard", task, 8)
        assert a.instruction == b.instruction and a.layout == b.layout
        assert a.layout != c.layout
    v1, v2 = make_episode("vln", "vln", 3), make_episode("vln", "vln", 3)
    assert v1.instruction == v2.instruction
    np.testing.assert_array_equal(v1.reference_path, v2.reference_path)


def test_instructions_follow_quard_templates():
    patterns = {
        "go_to": "go to the ", "go_avoid": " and avoid the obstacle", "go_through": "go through the ",
        "crawl": "crawl under the bar", "distinguish": "distinguish letter ", "unload": "unload the ball into the ",
    }
    for task, pattern in patterns.items():
        texts = [make_episode("quard", task, seed).instruction for seed in range(12)]
        assert all(t.startswith(pattern) or pattern in t for t in texts)
        endings = {t.split()[-1] for t in texts}
        assert endings & {"slowly", "normally", "quickly"}, f"{task}: no speed word in {texts}"


def test_vln_apartment_size_and_instruction():
    ep = make_episode("vln", "vln", 0)
    xmin, xmax, ymin, ymax = ep.layout.bounds
    assert 10 <= max(xmax - xmin, ymax - ymin) <= 20
    assert "stop" in ep.instruction.lower() or "wait" in ep.instruction.lower()
    assert ep.reference_path.shape[1] == 2 and len(ep.reference_path) > 10


def test_unknown_task_lists_valid_ones():
    with pytest.raises(ValueError, match="valid tasks: distinguish, go_to"):
        MobileVLAEnv(task="jump_over")
    with pytest.raises(ValueError, match="valid suites"):
        MobileVLAEnv(suite="habitat")


@pytest.mark.parametrize("task", [*QUARD_TASKS, "vln"])
def test_expert_solves_task_and_writes_valid_cot(task):
    env = MobileVLAEnv(suite="vln" if task == "vln" else "quard", task=task, image_size=32)
    seeds = (0,) if task == "vln" else (0, 1)
    for seed in seeds:
        records = list(expert_rollout(env, seed))
        last = records[-1]
        assert last.terminated and not last.truncated, f"{task} seed {seed}: expert did not stop in time"
        assert last.info["is_success"], f"{task} seed {seed}: {env.episode.instruction}"
        assert not any(r.info["is_success"] for r in records[:-1])  # success is reported at the end only
        recorder = CoTRecorder(env.episode, 10, np.random.default_rng(seed))
        for i, r in enumerate(records):
            recorder.add_step(i, r.facts, r.action)
        rows = recorder.finish(True, len(records))
        styles = {r["style"] for r in rows}
        assert styles == {"cot_step", "cot_episode", "cot_nav"}
        for row, rec in zip((r for r in rows if r["style"] == "cot_step"), records, strict=True):
            ok, reason = verify_completion(row["content"], gt_velocity=rec.action[:3], gt_action=int(rec.action[3]))
            assert ok, reason
    if task == "vln":
        m = last.info["vln_metrics"]
        assert m["SR"] == 1.0 and m["NE"] < 3.0 and 0.5 < m["SPL"] <= 1.0 and 0.5 < m["nDTW"] <= 1.0
    env.close()


def test_time_limit_truncates_without_success():
    env = MobileVLAEnv(task="go_to", image_size=32, episode_steps=5)
    env.reset(seed=0)
    for _ in range(5):
        _, reward, terminated, truncated, info = env.step(np.array([0.0, 0.0, 0.3, 0.0]))
    assert truncated and not terminated and not info["is_success"] and reward == 0.0
    env.close()


def test_gym_env_is_deterministic_per_seed():
    a, b = MobileVLAEnv(task="unload", image_size=32), MobileVLAEnv(task="unload", image_size=32)
    oa, _ = a.reset(seed=11)
    ob, _ = b.reset(seed=11)
    for cmd in ([0.4, 0.0, 0.2, 0], [0.4, 0.1, -0.2, 0], [0.0, 0.0, 0.0, 3], [0.2, 0.0, 0.0, 0]):
        oa, *_ = a.step(np.array(cmd, dtype=np.float32))
        ob, *_ = b.step(np.array(cmd, dtype=np.float32))
    np.testing.assert_array_equal(oa["pixels"]["rgb"], ob["pixels"]["rgb"])
    for key in ("depth", "points", "agent_pos"):
        np.testing.assert_array_equal(oa[key], ob[key])
    a.close(), b.close()


def _run(env, commands):
    """Step `commands`; -> the last observation and the list of (reward, terminated, truncated, is_success)."""
    signals = []
    for cmd in commands:
        obs, reward, terminated, truncated, info = env.step(np.array(cmd, dtype=np.float32))
        signals.append((reward, terminated, truncated, info["is_success"]))
    return obs, signals


def test_snapshot_restore_is_exact_across_episodes_and_the_ball_release():
    env = MobileVLAEnv(task="unload", image_size=32, episode_steps=12)
    env.reset(seed=11)
    at_snap, _ = _run(env, [[0.4, 0.0, 0.2, 0]] * 3)
    snap = env.snapshot()
    after = [[0.0, 0.0, 0.0, 3], [0.3, 0.1, -0.2, 0]] + [[0.5, 0.0, 0.0, 0]] * 7  # unload, then run into the limit
    first_obs, first_signals = _run(env, after)
    assert not env.world.carrying and first_signals[-1][2]  # the ball left, the time limit truncated
    first_ball = env.world.ball_position
    env.reset(seed=12)  # another scene in between: restore rebuilds the snapshot's own
    restored = env.restore(snap)
    assert env.episode.seed == 11 and env.world.carrying
    for key in ("depth", "points", "agent_pos"):  # the observation of that moment, rendered again
        np.testing.assert_array_equal(restored[key], at_snap[key])
    again_obs, again_signals = _run(env, after)
    assert again_signals == first_signals
    np.testing.assert_array_equal(again_obs["pixels"]["rgb"], first_obs["pixels"]["rgb"])
    for key in ("depth", "points", "agent_pos"):
        np.testing.assert_array_equal(again_obs[key], first_obs[key])
    np.testing.assert_array_equal(env.world.ball_position, first_ball)
    env.close()


@pytest.mark.parametrize("task", ["go_to", "distinguish"])
def test_success_if_stopped_reads_the_task_check_without_ending_the_episode(task):
    env = MobileVLAEnv(task=task, image_size=32)
    records = list(expert_rollout(env, 3, with_snapshots=True))
    assert records[-1].info["is_success"]  # the expert's own stop succeeded
    env.restore(records[0].snapshot)
    assert not env.success_if_stopped()  # at the start: stopping fails
    env.restore(records[-1].snapshot)
    steps = env._steps
    assert env.success_if_stopped() and env._steps == steps  # where the expert stopped: it succeeds, nothing stepped
    _, _, terminated, _, info = env.step(records[-1].action)
    assert terminated and info["is_success"]
    env.close()


def test_target_in_view_follows_the_camera_field_of_view():
    env = MobileVLAEnv(task="distinguish", image_size=32)
    records = list(expert_rollout(env, 3, with_snapshots=True))
    env.restore(records[-1].snapshot)
    assert env.target_in_view()  # the expert ends facing the target box
    for _ in range(20):  # turn left in place at 1 rad/s for 2 s: about 115 degrees, past the 45 degree half view
        env.step(np.array([0.0, 0.0, 1.0, 0.0], dtype=np.float32))
    assert not env.target_in_view()
    env.close()
    with pytest.raises(RuntimeError, match="reset"):
        MobileVLAEnv(task="go_to", image_size=32).target_in_view()


def test_stated_goal_reads_back_what_the_step_cot_writes_and_never_raises():
    from lerobot_mobilevla.envs.cot_text import restated_goal_prefix, stated_goal

    env = MobileVLAEnv(task="go_to", image_size=32)
    records = list(expert_rollout(env, 3))
    recorder = CoTRecorder(env.episode, 10, np.random.default_rng(0))
    for i, r in enumerate(records):
        recorder.add_step(i, r.facts, r.action)
    steps = [row for row in recorder.finish(True, len(records)) if row["style"] == "cot_step"]
    env.close()
    phrasings = set()
    for row, rec in zip(steps, records, strict=True):
        distance, bearing = stated_goal(row["content"])
        phrasings.add(row["content"].split("</think>")[0].split(". ")[1][:8])
        assert distance == pytest.approx(rec.facts["goal_distance"], abs=0.05 + 1e-9) and " So I " in row["content"]
        true_bearing = rec.facts["goal_bearing_deg"]
        assert bearing == (0.0 if abs(true_bearing) < 5 else pytest.approx(true_bearing, abs=0.5 + 1e-9))
    assert len(phrasings) == 2  # both of the writer's sentences were read
    assert stated_goal("The goal point is 1.5 m away, 30 degrees to my right.") == (1.5, -30.0)
    assert stated_goal("My goal lies straight ahead, 0.4 m from me.") == (0.4, 0.0)
    for junk in (None, 3, "", "The goal point is far away.", "The goal point is nan m away, straight ahead"):
        assert stated_goal(junk) is None
        assert restated_goal_prefix(junk, 1.0, 10.0) is None
    for row, rec in zip(steps, records, strict=True):  # restated with the truth: the writer's own text, cut there
        prefix = restated_goal_prefix(row["content"], rec.facts["goal_distance"], rec.facts["goal_bearing_deg"])
        assert row["content"].startswith(prefix) and prefix.endswith((" m from me.", "to my left.", "to my right.", "straight ahead.")) and "<answer>" not in prefix
    restated = restated_goal_prefix("<think>I am x. My goal lies 10 degrees to my left, 3.4 m from me. So I move.", 0.7, -144.4)
    assert restated == "<think>I am x. My goal lies 144 degrees to my right, 0.7 m from me."
    assert stated_goal(restated) == (0.7, -144.0)


@pytest.mark.parametrize("task", ["go_to", "go_through", "crawl"])
def test_the_perturbed_expert_recovers_and_records_its_own_commands(task):
    """DART: the env executes the expert's command with a turn-rate offset now and then; each record keeps the
    expert's command (vx, vy and the label untouched, the turn differing by at most the offset), the body goes
    elsewhere than the plain expert's (so its commands differ), and the expert still succeeds, stopping once."""
    env = MobileVLAEnv(task=task, image_size=32)
    plain = list(expert_rollout(env, 1))
    perturbed = list(expert_rollout(env, 1, perturbation=TurnPerturbation(0.1)))
    assert perturbed[-1].terminated and perturbed[-1].info["is_success"], f"{task}: the expert did not recover"
    changed = [r for r in perturbed if r.executed is not None]
    assert 0 < len(changed) < len(perturbed)
    for r in changed:
        np.testing.assert_array_equal(r.executed[[0, 1, 3]], r.action[[0, 1, 3]])
        assert 0 < abs(float(r.executed[2] - r.action[2])) <= 0.6 + 1e-6 and abs(float(r.executed[2])) <= MAX_YAW_RATE
    stop = DEFAULT_ACTIONS.index("stop")
    assert [int(r.action[3]) for r in perturbed].count(stop) == [int(r.action[3]) for r in plain].count(stop) == 1
    assert len(perturbed) != len(plain) or any((a.action != b.action).any() for a, b in zip(perturbed, plain, strict=True))
    unperturbed = list(expert_rollout(env, 1, perturbation=TurnPerturbation(0.0)))
    assert all(r.executed is None for r in unperturbed)
    np.testing.assert_array_equal(np.stack([r.action for r in unperturbed]), np.stack([r.action for r in plain]))


def test_a_perturbation_outside_its_range_is_refused():
    with pytest.raises(ValueError, match=r"perturbation rate 1.5: expected a probability in \[0, 1\]"):
        TurnPerturbation(1.5)
    with pytest.raises(ValueError, match="expected max_wz > 0"):
        TurnPerturbation(0.1, max_wz=0.0)
