"""Whole-episode GRPO: each group is N sampled episodes of one seeded start in the real MuJoCo world, every
decision row carrying its episode's success and progress; `--mode episodes` runs with a past-frame policy."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from grpo_stage_helpers import WORLD_SMALL, reward_parts, run_world_mode, train_sft

from lerobot_mobilevla import cot
from lerobot_mobilevla.rl.episodes import Decision, EpisodeStart, EpisodeWorld, SampledEpisode, decision_picks
from lerobot_mobilevla.rl.grpo import GRPOConfig, group_advantages
from lerobot_mobilevla.rl.stage_config import EpisodesConfig


def assert_past_frames_as_select_action_keeps_them(episode: SampledEpisode) -> None:
    """Two past frames, a decision every 3 steps (= frame_stride): decision k reads decisions k-1 and k, the
    first reads its own frame twice."""
    rgb = [dec.observation["pixels"]["rgb"] for dec in episode.decisions]
    np.testing.assert_array_equal(episode.decisions[0].past_rgb, np.stack([rgb[0], rgb[0]]))
    for k in range(1, len(rgb)):
        np.testing.assert_array_equal(episode.decisions[k].past_rgb, np.stack([rgb[k - 1], rgb[k]]))


def test_a_step_samples_n_episodes_per_start_and_groups_the_rows_by_start(sft_checkpoint):
    from lerobot_mobilevla.rl.policy_bridge import load_for_grpo

    policy, pre, _ = load_for_grpo(sft_checkpoint)
    policy.config.num_frames, policy.config.frame_stride = 2, 3  # as `--policy.path=<ckpt> --policy.num_frames=2` does
    n, d_count, max_decisions = 3, 3, 4

    def world_of(seed: int) -> EpisodeWorld:
        return EpisodeWorld(policy, pre, EpisodesConfig(task="go_to,crawl", hold_steps=3, max_decisions=max_decisions,
                                                        decisions_per_episode=d_count), seed=seed)

    world = world_of(7)
    cfg = GRPOConfig(num_generations=n, samples_per_step=2, max_completion_length=40)
    starts = next(world.start_source(2)).reward_columns["start"]
    assert [(s.task, s.seed) for s in starts] == [("go_to", 7), ("crawl", 8)]
    episodes = world.run_episodes(policy.model, policy.tokenizer, starts, cfg)
    groups = world.rows(episodes, n, policy.tokenizer.pad_token_id, step=1)
    again = world.rows(episodes, n, policy.tokenizer.pad_token_id, step=1)
    world.close()
    # a step's draws depend on (seed, step) only, not on the draws before it (a resumed run draws the same)
    assert torch.equal(again.completion_ids, groups.completion_ids)

    assert len(episodes) == 2 * n
    for e in episodes:  # each decision records whether its answer parsed (an unparsable one is the safe stop)
        for dec in e.decisions:
            assert dec.answer_parsed == cot.parse_completion(dec.completion, policy.config.actions, policy.config.limits).ok
        assert e.unparsable_stop == (e.stopped and not e.decisions[-1].answer_parsed)
    for b, start in enumerate(starts):
        copies = episodes[b * n:(b + 1) * n]
        assert all(e.start == start for e in copies)
        first = copies[0].decisions[0].observation["pixels"]["rgb"]
        for e in copies[1:]:  # the same seeded start: the same first frame
            np.testing.assert_array_equal(e.decisions[0].observation["pixels"]["rgb"], first)
        for copy, e in enumerate(copies):
            assert 1 <= len(e.decisions) <= max_decisions
            assert not e.decisions[0].stop_would_succeed  # the task's check, read at the start: stopping there fails
            assert e.success in (0.0, 1.0) and -1.0 <= e.progress <= 1.0
            assert e.success == 0.0 or e.stopped  # a success ends with the policy's stop
            assert e.failed_stop == float(e.stopped and e.success == 0.0)  # a time-out is not a failed stop
            assert e.end_distance == pytest.approx(world.step_envs(starts, n)[b * n + copy].goal_distance())
            assert_past_frames_as_select_action_keeps_them(e)
    # a sampled first decision often stops (a malformed answer parses to stop), so one step may hold no episode
    # past its first decision (CI met 6 of 6): more seeded steps until one does, each checked the same way
    longer = [e for e in episodes if len(e.decisions) > 1]
    for seed in range(100, 106):
        if longer:
            break
        more_world = world_of(seed)
        more = more_world.run_episodes(policy.model, policy.tokenizer, next(more_world.start_source(2)).reward_columns["start"], cfg)
        more_world.close()
        for e in more:
            assert_past_frames_as_select_action_keeps_them(e)
        longer = [e for e in more if len(e.decisions) > 1]
    assert longer, "the episodes must run past their first decision"

    # rows ordered (start b, draw d, copy n): each group of n contiguous rows is one start's n episodes
    assert groups.completion_ids.shape[0] == 2 * d_count * n
    for b in range(2):
        for d in range(d_count):
            for copy in range(n):
                row, episode = (b * d_count + d) * n + copy, episodes[b * n + copy]
                assert groups.reward_columns["start"][row] == starts[b]
                assert groups.reward_columns["success"][row] == episode.success
                assert groups.reward_columns["progress"][row] == episode.progress
                ids = groups.completion_ids[row][groups.completion_mask[row].bool()]
                matches = [dec for dec in episode.decisions if torch.equal(dec.completion_ids, ids)]
                assert matches and groups.completions[row] == matches[0].completion  # the ids generate sampled there
    # the rebuilt prompts read what the policy read at that decision
    row0 = episodes[0].decisions[[torch.equal(dec.completion_ids, groups.completion_ids[0][groups.completion_mask[0].bool()])
                                  for dec in episodes[0].decisions].index(True)]
    alone = world.observation_batch([row0.observation], [episodes[0].instruction], [row0.past_rgb], {})
    assert torch.equal(groups.extras["pixel_values"][0], alone.model_inputs["pixel_values"][0])
    # rows with and without past frames cannot share one batch (the frame axis would differ)
    with pytest.raises(ValueError, match="past_rgb: 1 of 2 rows have no past frames"):
        world.observation_batch([row0.observation] * 2, [episodes[0].instruction] * 2, [row0.past_rgb, None], {})
    # with the episode rewards alone, every row of an episode gets the episode's group-relative advantage
    rewards = torch.tensor(groups.reward_columns["success"]) + torch.tensor(groups.reward_columns["progress"])
    advantages, _ = group_advantages(rewards, n, "group")
    by_draw = advantages.view(2, d_count, n)
    assert torch.allclose(by_draw, by_draw[:, :1].expand_as(by_draw), atol=1e-6)
    outcome = torch.tensor([e.success + e.progress for e in episodes]).view(2, n)
    expected = (outcome - outcome.mean(dim=1, keepdim=True)) / (outcome.std(dim=1, keepdim=True) + 1e-4)
    assert torch.allclose(by_draw[:, 0], expected, atol=1e-4)

    # keep_last_decision: draw 0 of every episode that ended with its stop is that stop, the rest as before
    assert any(e.stopped for e in episodes), "some episodes must end with a stop for this check"
    world.settings.keep_last_decision = True
    kept = world.rows(episodes, n, policy.tokenizer.pad_token_id, step=1)
    for b in range(2):
        for copy in range(n):
            episode, row = episodes[b * n + copy], b * d_count * n + copy  # draw 0 of (start b, copy)
            if episode.stopped:
                assert torch.equal(kept.completion_ids[row][kept.completion_mask[row].bool()], episode.decisions[-1].completion_ids)


def test_starts_of_one_task_in_one_step_each_get_their_own_envs(sft_checkpoint):
    """Two starts of one task in a step: each of the 2*N episodes runs in an env of its own, reset to its own
    seed (they shared the task's N envs once, each env stepped by two episodes, the first start's reading the
    second's scene)."""
    from lerobot_mobilevla.rl.policy_bridge import load_for_grpo

    policy, pre, _ = load_for_grpo(sft_checkpoint)
    n = 2
    world = EpisodeWorld(policy, pre, EpisodesConfig(task="crawl", hold_steps=3, max_decisions=3), seed=11)
    starts = next(world.start_source(2)).reward_columns["start"]
    assert [(s.task, s.seed) for s in starts] == [("crawl", 11), ("crawl", 12)]
    envs = world.step_envs(starts, n)
    assert len({id(env) for env in envs}) == 2 * n
    assert world.step_envs(starts, n) == envs  # the same envs step after step
    episodes = world.run_episodes(policy.model, policy.tokenizer, starts, GRPOConfig(num_generations=n, max_completion_length=40))
    for k, (env, episode) in enumerate(zip(envs, episodes, strict=True)):
        assert env.episode.seed == episode.start.seed == starts[k // n].seed
        assert episode.end_distance == pytest.approx(env.goal_distance())
        assert episode.instruction == env.episode.instruction
    # each start's first frame is its own scene's: the two seeds' differ, the copies of one start agree
    first = [e.decisions[0].observation["pixels"]["rgb"] for e in episodes]
    np.testing.assert_array_equal(first[0], first[1])
    np.testing.assert_array_equal(first[2], first[3])
    assert not np.array_equal(first[0], first[2])
    world.close()


def test_decision_picks_draw_uniformly_or_keep_the_last_decision_first():
    rng = np.random.default_rng(0)
    plain = np.stack([decision_picks(10, 4, False, rng) for _ in range(4000)])
    assert all(len(set(row)) == 4 for row in plain)  # without replacement when the episode is long enough
    assert np.allclose(np.bincount(plain.ravel(), minlength=10) / plain.size, 0.1, atol=0.01)
    kept = np.stack([decision_picks(10, 4, True, rng) for _ in range(4000)])
    assert (kept[:, 0] == 9).all() and (kept[:, 1:] < 9).all() and all(len(set(row)) == 4 for row in kept)
    assert np.allclose(np.bincount(kept[:, 1:].ravel(), minlength=9) / kept[:, 1:].size, 1 / 9, atol=0.01)
    assert decision_picks(1, 4, True, rng).tolist() == [0, 0, 0, 0]  # a one-decision episode: its stop four times
    short = decision_picks(3, 4, True, rng)
    assert short[0] == 2 and set(short[1:]) <= {0, 1}  # fewer before it than draws: with replacement
    assert decision_picks(5, 1, True, rng).tolist() == [4]


def test_missed_and_unparsable_stops_are_counted_per_episode():
    def episode(would_succeed: list[bool], stopped: bool, success: float = 0.0) -> SampledEpisode:
        decisions = [Decision({}, None, torch.zeros(1, dtype=torch.long), "", w) for w in would_succeed]
        return SampledEpisode(EpisodeStart("go_to", 0), "", decisions, success=success, stopped=stopped)

    good = episode([False, False, True], stopped=True, success=1.0)  # walked on, then stopped where it succeeds
    early = episode([False, False, False], stopped=True)  # a stop away from the goal
    missed = episode([False, True, True], stopped=False)  # went on twice where stopping would have succeeded
    assert (good.missed_stops, early.missed_stops, missed.missed_stops) == (0, 0, 2)
    assert [e.failed_stop for e in (good, early, missed)] == [0.0, 1.0, 0.0]  # a time-out is not a failed stop
    assert not (good.unparsable_stop or early.unparsable_stop or missed.unparsable_stop)
    garbled = episode([False, False], stopped=True)
    garbled.decisions[-1].answer_parsed = False  # its last answer did not parse: the contract's safe stop ended it
    assert garbled.unparsable_stop and garbled.failed_stop == 1.0
    garbled.stopped = False  # an unparsable answer before a time-out ended nothing
    assert not garbled.unparsable_stop


def test_settings_are_checked():
    with pytest.raises(ValueError, match="episodes.decisions_per_episode=0"):
        EpisodesConfig(decisions_per_episode=0)
    with pytest.raises(ValueError, match="episodes.max_decisions=0"):
        EpisodesConfig(max_decisions=0)
    with pytest.raises(ValueError, match="episodes.task='fly'"):
        EpisodesConfig(task="fly")


@pytest.mark.e2e
def test_stage_cli_episodes_mode_with_past_frames_runs_and_saves(expert_dataset, tmp_path):
    checkpoint = train_sft(expert_dataset, tmp_path / "sft", steps=2, num_frames=2, frame_stride=3)
    config = {"grpo": {**WORLD_SMALL, "samples_per_step": 1},
              "episodes": {"task": "go_to", "hold_steps": 3, "max_decisions": 3, "decisions_per_episode": 2}}
    out, records = run_world_mode(checkpoint, config, tmp_path)
    assert len(records) == 2
    for success, progress, format_ in reward_parts(records, ("success", "progress", "format")):
        assert 0.0 <= success <= 1.0 and -1.0 <= progress <= 1.0 and 0.0 <= format_ <= 1.0
    steps = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert [s["step"] for s in steps] == [1, 2]
    assert all(s["episodes"] == 3 and 3 <= s["decisions"] <= 9 and 0 <= s["successes"] <= s["stops"] <= 3
               and 0 <= s["missed_stops"] <= s["decisions"] and 0 <= s["unparsable_stops"] <= s["stops"] for s in steps)
    # the mean distance of a step's failed stops (m), null in a step without one
    assert all((s["failed_stop_distance_m"] is None) == (s["stops"] == s["successes"]) for s in steps)
    assert all(s["failed_stop_distance_m"] is None or s["failed_stop_distance_m"] >= 0 for s in steps)
    # each step's time splits into the episodes, their rows, and the update after them
    for s, r in zip(steps, records, strict=True):
        assert s["rollout_s"] > 0 and s["rows_s"] > 0 and s["rollout_s"] + s["rows_s"] <= r["generation_time_s"] < r["step_time_s"]
    summary = json.loads((out / "grpo_summary.json").read_text())
    assert summary["mode"] == "episodes" and summary["rewards_enabled"] == ["success", "progress", "format"]
    saved = json.loads((out / "pretrained_model" / "config.json").read_text())
    assert (saved["num_frames"], saved["frame_stride"]) == (2, 3)
    assert [s["starts"] for s in steps] == [[["go_to", 0]], [["go_to", 1]]]  # start i is episode seed + i
    # a run that died after saving step 1 resumes on the start the uninterrupted run drew for step 2
    progress = json.loads((out / "grpo_progress.json").read_text())
    (out / "grpo_progress.json").write_text(json.dumps({**progress, "step": 1}))
    run_world_mode(checkpoint, config, tmp_path)
    resumed = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert [(s["step"], s["starts"]) for s in resumed[2:]] == [(2, [["go_to", 1]])]
