"""Whole-episode GRPO (ours, beyond the paper): each group is N sampled episodes from the same seeded start in
the MuJoCo world, rewarded by how the EPISODE ended, with the paper's format reward kept.

Why: the offline mode rewards agreement with the expert one decision at a time, which did not turn into
closed-loop success here (nor did the online, visited and mixed modes, now on the git tag
`grpo-research-options`, docs/EXPERIMENTS.md). This mode rewards the outcome itself, with every decision of an episode sharing its episode's advantage (REINFORCE with the
group's mean as baseline, as GRPO for multi-turn agents does).

One GRPO step (B = `samples_per_step` starts, N = `num_generations` episodes per start):

1. Start i (the step's b-th: i = step index * B + b) is episode `seed + i` (the run's seed) of task `tasks[i mod len(tasks)]`;
   its N copies are reset with that seed (the same scene, the same body pose), each in an env of its own, also
   when the step holds several starts of one task (`EpisodeWorld.step_envs`).
2. The B*N episodes run in lockstep: at each decision, one SAMPLED completion per live episode (one
   `generate` call for all of them, the GRPO temperature), parsed by the CoT contract (an unparsable one is
   `stop`, as on the robot) and held for `hold_steps` control steps, until the episode ends (`stop`, the time
   limit) or `max_decisions`. A policy with past frames reads them as `select_action` keeps them
   (`FrameHistory`: every control step's frame, the stride's picks at a decision).
3. Per episode: `success` (1.0 when it ended with `info["is_success"]`, else 0.0) and `progress`
   ((d_0 - d_end) / d_0, d the body's distance to the episode's goal in m, clipped to [-1, 1]).
4. `decisions_per_episode` (D) decisions of every episode are drawn (with replacement when it made fewer;
   with `keep_last_decision`, draw 0 of an episode that ended with a stop is that stop) and become the
   step's rows, ordered (start b, draw d, copy n): the N rows of (b, d) are start b's N episodes, contiguous,
   so `train_grpo`'s group advantage over N rows is the episode-relative one,
   A_n = (r_n - mean(r)) / (std(r) + eps),
   r_n = w_s * success_n + w_p * progress_n + w_f * format(row).
   A row's tokens are the ids `generate` sampled there; its prompt is rebuilt from the kept observation.

`EpisodeWorld(policy, preprocessor, settings, seed)`: `start_source(samples_per_step)` is the `PromptSource`
(the starts only) and `generate_fn` the hook for `train_grpo(..., generate_fn=...)`; the reward functions are
`EPISODE_REWARD_FUNCTIONS` (success, progress and the paper's format). Each step appends one JSON line to `log_path`: its episodes, decisions,
stops, successes, `missed_stops` (decisions that went on where stopping would have succeeded),
`failed_stop_distance_m` (the mean d_end of its failed stops, null without one), `unparsable_stops` (episodes
ended by the safe stop of an answer that did not parse), starts ([task, seed] each) and
the seconds of its two parts.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lerobot_mobilevla import cot
from lerobot_mobilevla.evaluation import episode_ending
from lerobot_mobilevla.rewards import format_reward

from .grpo import Groups, GRPOConfig, PromptBatch, generate_groups, pad_token_id
from .policy_bridge import observation_prompt_batch
from .rollouts import EnvPool, EpisodeFrames, env_observations_to_batch
from .stage_config import EpisodesConfig


@dataclass
class EpisodeStart:
    """A start: episode `seed` of `task`."""

    task: str
    seed: int


@dataclass
class Decision:
    """What the policy read and wrote at one decision of a sampled episode."""

    observation: dict
    past_rgb: np.ndarray | None  # (T, H, W, 3) uint8, oldest first (num_frames > 1), else None
    completion_ids: torch.Tensor  # (L,) the sampled token ids, EOS included when generated
    completion: str
    stop_would_succeed: bool = False  # whether stopping at this decision's state would succeed (the task's check)
    answer_parsed: bool = True  # False: the completion did not parse and the CoT contract sent its safe stop


@dataclass
class SampledEpisode:
    """One of a group's N episodes: its decisions and how it ended."""

    start: EpisodeStart
    instruction: str
    decisions: list[Decision] = field(default_factory=list)
    success: float = 0.0
    progress: float = 0.0
    stopped: bool = False
    end_distance: float = float("nan")  # d_end: the body's distance to the goal where the episode ended (m)

    @property
    def failed_stop(self) -> float:
        """1.0 when the episode ended with the policy's stop but not at the goal (`evaluation.episode_ending`'s
        "failed stop", as eval.py counts them), else 0.0."""
        return float(episode_ending(bool(self.success), self.stopped) == "failed stop")

    def stopped_at(self, index: int) -> bool:
        """Whether decision `index` was the policy's stop (the last decision of an episode that ended with one)."""
        return self.stopped and index == len(self.decisions) - 1

    @property
    def unparsable_stop(self) -> bool:
        """Whether the episode ended with the safe stop of an answer that did not parse (a failed stop that the
        policy's command never chose)."""
        return self.stopped and bool(self.decisions) and not self.decisions[-1].answer_parsed

    @property
    def missed_stops(self) -> int:
        """How many of its decisions went on where stopping would have succeeded."""
        return sum(d.stop_would_succeed and not self.stopped_at(k) for k, d in enumerate(self.decisions))


def success_reward(prompts, completions, success, **_) -> list[float]:
    """1.0 where the row's episode ended successfully (`info["is_success"]`), else 0.0."""
    return [float(v) for v in success]


def progress_reward(prompts, completions, progress, **_) -> list[float]:
    """The row's episode's progress towards its goal in [-1, 1] (module docstring, 3)."""
    return [float(p) for p in progress]


#: The episodes mode's reward functions by name, in log order.
EPISODE_REWARD_FUNCTIONS = {"success": success_reward, "progress": progress_reward, "format": format_reward}


def decision_picks(length: int, count: int, keep_last: bool, rng: np.random.Generator) -> np.ndarray:
    """Which of an episode's `length` decisions become its `count` rows -> (count,) indices. Drawn uniformly,
    with replacement only when the episode made fewer than `count`; with `keep_last`, draw 0 is the last
    decision and the other `count - 1` are drawn from the ones before it (the last again if it is the only one)."""
    if not keep_last:
        return rng.choice(length, size=count, replace=length < count)
    before = length - 1
    rest = rng.choice(before, size=count - 1, replace=before < count - 1) if before else np.zeros(count - 1, dtype=int)
    return np.concatenate([[length - 1], rest]).astype(int)


class EpisodeWorld:
    """The envs, the starts and the sampled episodes of the episodes mode for one policy."""

    def __init__(self, policy: Any, preprocessor: Any, settings: EpisodesConfig, seed: int = 0,
                 log_path: str | Path | None = None, first_step: int = 1) -> None:
        self.policy, self.preprocessor, self.settings, self.seed = policy, preprocessor, settings, seed
        self.use_points = policy.config.has_points_input
        self.env_pool = EnvPool(policy.config, settings.suite, settings.image_size)
        self.log_path = Path(log_path) if log_path is not None else None
        self.steps_log: list[dict] = []  # per GRPO step (numbered from `first_step`): episodes, stops, successes
        self.first_step = first_step

    def step_envs(self, starts: list[EpisodeStart], n: int) -> list[Any]:
        """The B*N envs of a step's episodes, start b's N at b*N .. b*N+N-1, every episode its own env also when
        several starts of the step share a task (`EnvPool.take`)."""
        return self.env_pool.take([start.task for start in starts for _ in range(n)])

    def start_source(self, samples_per_step: int, first_start: int = 0) -> Iterator[PromptBatch]:
        """Endless `PromptBatch`es naming `samples_per_step` starts (no model inputs: `generate_fn` runs them)."""
        tasks = self.settings.tasks
        i = first_start
        while True:
            starts = [EpisodeStart(tasks[(i + b) % len(tasks)], self.seed + i + b) for b in range(samples_per_step)]
            i += samples_per_step
            yield PromptBatch({}, [f"{s.task} seed {s.seed}" for s in starts], {"start": starts})

    # ------------------------------------------------------------------------------------------ episodes
    def observation_batch(self, observations: list[dict], instructions: list[str], past_rgb: list | None,
                          columns: dict[str, list]) -> PromptBatch:
        """Env observations (and their past frames) -> the policy's preprocessed inputs -> `PromptBatch`."""
        batch = env_observations_to_batch(observations, instructions, self.policy.config.depth_unit, self.use_points, past_rgb)
        return observation_prompt_batch(self.policy, self.preprocessor(batch), columns)

    def run_episodes(self, model: Any, tokenizer: Any, starts: list[EpisodeStart], cfg: GRPOConfig,
                     sample: Callable[[PromptBatch, list[Any]], Groups] | None = None) -> list[SampledEpisode]:
        """N sampled episodes per start, all in lockstep -> B*N episodes, start b's copies at b*N .. b*N+N-1.
        `sample`: a decision's completions from the running episodes' batch and their envs (one row each); None:
        `generate_groups` at the GRPO settings."""
        config, s, n = self.policy.config, self.settings, cfg.num_generations
        envs = self.step_envs(starts, n)
        episodes = [SampledEpisode(start, "") for start in starts for _ in range(n)]
        observations = [env.reset(seed=episode.start.seed)[0] for env, episode in zip(envs, episodes, strict=True)]
        frames = [EpisodeFrames(config) for _ in envs]
        start_distance = []
        for k, (env, episode) in enumerate(zip(envs, episodes, strict=True)):
            episode.instruction = env.episode.instruction
            start_distance.append(env.goal_distance())
            frames[k].seen(observations[k])
        running = list(range(len(envs)))
        for _ in range(s.max_decisions):
            if not running:
                break
            pasts = [frames[k].past() for k in running]
            batch = self.observation_batch([observations[k] for k in running], [episodes[k].instruction for k in running],
                                           pasts, {})
            if sample is None:
                groups = generate_groups(model, tokenizer, batch, cfg, num_generations=1)
            else:
                groups = sample(batch, [envs[k] for k in running])
            still = []
            for row, k in enumerate(running):
                ids = groups.completion_ids[row][groups.completion_mask[row].bool()].cpu()
                parsed = cot.parse_completion(groups.completions[row], config.actions, config.limits)
                episodes[k].decisions.append(Decision(observations[k], pasts[row], ids, groups.completions[row],
                                                      envs[k].success_if_stopped(), parsed.ok))
                command = parsed.as_vector()
                ended = False
                for _ in range(s.hold_steps):
                    observations[k], _, terminated, truncated, info = envs[k].step(command)
                    frames[k].seen(observations[k])
                    if terminated or truncated:
                        ended = True
                        episodes[k].stopped = bool(terminated)
                        episodes[k].success = float(bool(info.get("is_success", False)))
                        break
                if not ended:
                    still.append(k)
            running = still
        for k, episode in enumerate(episodes):
            before = max(start_distance[k], 1e-6)
            episode.end_distance = envs[k].goal_distance()
            episode.progress = float(np.clip((start_distance[k] - episode.end_distance) / before, -1.0, 1.0))
        return episodes

    def rows(self, episodes: list[SampledEpisode], n: int, pad_id: int, step: int) -> Groups:
        """B*N episodes of GRPO step `step` -> the loss's B*D*N rows, ordered (start b, draw d, copy n) (module
        docstring, 4). The draws come from a stream of their own per (seed, step), so a resumed run draws what
        the uninterrupted one would."""
        d_count = self.settings.decisions_per_episode
        rng = np.random.default_rng((self.seed, step))
        picks = [decision_picks(len(e.decisions), d_count, self.settings.keep_last_decision and e.stopped, rng) for e in episodes]
        chosen: list[tuple[SampledEpisode, Decision]] = []
        for b in range(len(episodes) // n):
            for d in range(d_count):
                for copy in range(n):
                    episode = episodes[b * n + copy]
                    chosen.append((episode, episode.decisions[int(picks[b * n + copy][d])]))
        columns = {"success": [e.success for e, _ in chosen], "progress": [e.progress for e, _ in chosen],
                   "start": [e.start for e, _ in chosen]}
        batch = self.observation_batch([dec.observation for _, dec in chosen], [e.instruction for e, _ in chosen],
                                       [dec.past_rgb for _, dec in chosen], columns)
        extras = dict(batch.model_inputs)
        prompt_ids, prompt_mask = extras.pop("input_ids"), extras.pop("attention_mask")
        width = max(1, max(len(dec.completion_ids) for _, dec in chosen))
        completion_ids = torch.full((len(chosen), width), pad_id, dtype=prompt_ids.dtype)
        completion_mask = torch.zeros((len(chosen), width), dtype=prompt_mask.dtype)
        for row, (_, dec) in enumerate(chosen):
            completion_ids[row, : len(dec.completion_ids)] = dec.completion_ids
            completion_mask[row, : len(dec.completion_ids)] = 1
        device = prompt_ids.device
        return Groups(prompt_ids, prompt_mask, completion_ids.to(device), completion_mask.to(device), extras,
                      batch.prompts, [dec.completion for _, dec in chosen], columns)

    def generate_fn(self, model: Any, tokenizer: Any, batch: PromptBatch, cfg: GRPOConfig) -> Groups:
        """`train_grpo`'s hook: the starts' N sampled episodes each, then their rows (module docstring). The step's
        log line times both parts (`rollout_s`: the episodes; `rows_s`: rebuilding the drawn decisions' inputs)."""
        t0 = time.perf_counter()
        episodes = self.run_episodes(model, tokenizer, batch.reward_columns["start"], cfg)
        t1 = time.perf_counter()
        step = self.first_step + len(self.steps_log)
        groups = self.rows(episodes, cfg.num_generations, pad_token_id(tokenizer), step)
        failed_stop_distances = [e.end_distance for e in episodes if e.failed_stop]
        record = {"step": step, "episodes": len(episodes),
                  "decisions": sum(len(e.decisions) for e in episodes), "stops": sum(e.stopped for e in episodes),
                  "successes": int(sum(e.success for e in episodes)),
                  "missed_stops": sum(e.missed_stops for e in episodes),
                  "unparsable_stops": sum(e.unparsable_stop for e in episodes),
                  "failed_stop_distance_m": float(np.mean(failed_stop_distances)) if failed_stop_distances else None,
                  "progress": float(np.mean([e.progress for e in episodes])),
                  "starts": [[start.task, start.seed] for start in batch.reward_columns["start"]],
                  "rollout_s": t1 - t0, "rows_s": time.perf_counter() - t1}
        self.steps_log.append(record)
        if self.log_path is not None:
            with self.log_path.open("a") as f:
                f.write(json.dumps(record) + "\n")
        return groups

    def close(self) -> None:
        self.env_pool.close()
