"""Online GRPO (beyond the paper): each group is N rollouts from the same seeded start in the MuJoCo world.

Design (short horizon, one decision per group member):

1. A start = a seeded episode of `MobileVLAEnv` (`suite`, `task`) advanced along the scripted expert's own
   trajectory to a step k drawn uniformly from the expert's episode (so starts cover the whole task, the
   states right before the expert stops included). The expert runs once per start; the env's snapshot at
   step k restores that state exactly (`MobileVLAEnv.snapshot` / `restore`: no replay).
2. The policy sees the start's observation (RGB, depth, points, state, instruction) through the
   checkpoint's preprocessor and samples N completions in ONE `generate` call (`grpo.generate_groups`).
3. Each completion is parsed with the CoT contract (an unparsable one gives stop, as on the robot), the
   world is restored to the start, and the command is executed for `hold_steps` control steps (a decision
   held as the policy holds it), or until the episode ends ("stop" ends it, as in the env).
4. The rollout fills two reward columns per completion: `success` (1.0 when the episode ended and
   `info["is_success"]`, else 0.0) and `progress` (the decrease of the distance to the episode's goal,
   divided by the largest possible in `hold_steps` at the forward speed limit: in [-1, 1]).
   `ONLINE_REWARD_FUNCTIONS` reads them: `success_reward`, `progress_reward`, and the paper's
   `format_reward` kept.

`RolloutWorld(policy, preprocessor, settings)` holds the env; `start_source(samples_per_step)` is the
`PromptSource` and `generate_fn` the hook for `train_grpo(..., generate_fn=...)`.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from lerobot_mobilevla import cot
from lerobot_mobilevla.policy.frame_history import FrameHistory
from lerobot_mobilevla.rewards import format_reward

from .grpo import GRPOConfig, Groups, PromptBatch, generate_groups
from .policy_bridge import observation_prompt_batch

if TYPE_CHECKING:  # the envs (MuJoCo) load only when a RolloutWorld is made
    from lerobot_mobilevla.envs.gym_env import EnvSnapshot, MobileVLAEnv


@dataclass
class OnlineSettings:
    """The online mode's world: `suite` "quard" (with `task`: a QUARD task, several comma-separated, or "all"
    for the six, taken in turn start by start) or "vln"; seconds = steps / fps."""

    suite: str = "quard"
    task: str = "go_to"
    hold_steps: int = 5  # control steps each sampled decision is executed for (0.5 s at 10 fps)
    seed: int = 0  # episode seeds are seed, seed + 1, ...
    image_size: int | None = None  # None: the policy's RGB feature size

    def __post_init__(self) -> None:
        if self.hold_steps < 1:
            raise ValueError(f"online hold_steps={self.hold_steps}: expected >= 1")
        if not self.tasks:  # also validates the task names
            raise ValueError(f"online task={self.task!r}: expected a QUARD task, a comma-separated list or 'all'")

    @property
    def tasks(self) -> tuple[str, ...]:
        """The tasks the starts cycle through (("vln",) for the VLN suite)."""
        from lerobot_mobilevla.envs.quard import QUARD_TASKS, check_task

        if self.suite == "vln":
            return ("vln",)
        if self.task == "all":
            return QUARD_TASKS
        return tuple(check_task(t.strip()) for t in self.task.split(","))


@dataclass
class ClosedLoopSettings(OnlineSettings):
    """The online world's settings plus `max_decisions`: how many decisions an episode the policy runs itself
    (visited and episodes modes) lasts at most."""

    max_decisions: int = 60  # x 5 steps = 30 s at 10 fps: past every QUARD time limit (20 s at most); VLN (60 s) needs 120

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.max_decisions < 1:
            raise ValueError(f"online max_decisions={self.max_decisions}: expected >= 1")


class EpisodeFrames:
    """One env episode's past RGB frames as `select_action` keeps them, for a policy with `num_frames > 1`
    (every control step's frame; the stride's picks at a decision). With `num_frames == 1` it keeps nothing."""

    def __init__(self, policy_config: Any) -> None:
        with_past = policy_config.num_frames > 1
        self.history = FrameHistory(policy_config.num_frames, policy_config.frame_stride) if with_past else None

    def seen(self, observation: dict) -> None:
        """A control step's observation: its RGB frame (H, W, 3) joins the history."""
        if self.history is not None:
            self.history.push(torch.from_numpy(observation["pixels"]["rgb"][None]))

    def past(self) -> np.ndarray | None:
        """The frames the policy reads now -> (T, H, W, 3) uint8, oldest first; None without past frames."""
        return None if self.history is None else self.history.stacked()[0].numpy()


@dataclass
class Start:
    """A restorable start state: the episode's snapshot at the expert's step `step`."""

    snapshot: EnvSnapshot = field(repr=False)
    instruction: str = ""
    task: str = "go_to"

    @property
    def seed(self) -> int:
        return self.snapshot.seed

    @property
    def step(self) -> int:
        return self.snapshot.steps


@dataclass
class Outcome:
    """What one rollout measured: success in [0, 1], progress in [-1, 1] (see the module docstring)."""

    success: float
    progress: float
    ended: bool


class RolloutWorld:
    """The env, the starts and the rollouts of the online mode for one policy."""

    def __init__(self, policy: Any, preprocessor: Any, settings: OnlineSettings) -> None:
        require_one_frame(policy.config)
        self.policy, self.preprocessor, self.settings = policy, preprocessor, settings
        self.use_points = policy.config.has_points_input
        self.env_pool = EnvPool(policy.config, settings.suite, settings.image_size)  # one env per task: one start at a time
        self.env = self.task_env(settings.tasks[0])  # the env of the latest start made or restored

    def task_env(self, task: str) -> MobileVLAEnv:
        """The world's env of `task` (the same one every time)."""
        return self.env_pool.take([task])[0]

    # ------------------------------------------------------------------------------------------ starts
    def make_start(self, seed: int, task: str | None = None) -> tuple[Start, dict]:
        """Run the expert on episode `seed` of `task` (default: the first), pick a step k uniformly (from a
        stream of its own per (world seed, episode seed): a resumed run picks what the uninterrupted one would).
        -> (start, the observation at k)."""
        from lerobot_mobilevla.envs import expert_rollout

        task = task or self.settings.tasks[0]
        self.env = self.task_env(task)
        records = list(expert_rollout(self.env, seed, with_snapshots=True))
        k = int(np.random.default_rng((self.settings.seed, seed)).integers(0, len(records)))
        return Start(records[k].snapshot, self.env.episode.instruction, task), records[k].observation

    def restore(self, start: Start) -> None:
        """Put the env back in the state of `start` (its snapshot; the scene is rebuilt only for a new seed)."""
        self.env = self.task_env(start.task)
        self.env.restore(start.snapshot)

    def prompt_batch(self, starts: list[Start], observations: list[dict]) -> PromptBatch:
        """B env observations -> the policy's preprocessed inputs -> `PromptBatch` with a `start` column."""
        batch = env_observations_to_batch(observations, [s.instruction for s in starts], self.policy.config.depth_unit,
                                          self.use_points)
        return observation_prompt_batch(self.policy, self.preprocessor(batch), {"start": starts})

    def start_source(self, samples_per_step: int, first_start: int = 0) -> Iterator[PromptBatch]:
        """Endless `PromptBatch`es of `samples_per_step` fresh starts: start i (i >= first_start) is episode
        seed + i of task i mod the number of tasks."""
        tasks = self.settings.tasks
        i = first_start
        while True:
            pairs = [self.make_start(self.settings.seed + i + j, tasks[(i + j) % len(tasks)]) for j in range(samples_per_step)]
            i += samples_per_step
            yield self.prompt_batch([p[0] for p in pairs], [p[1] for p in pairs])

    # ---------------------------------------------------------------------------------------- rollouts
    def rollout(self, start: Start, completion: str) -> Outcome:
        """Execute the parsed `completion` from `start` for `hold_steps` steps (or until the episode ends)."""
        cfg = self.policy.config
        command = cot.parse_completion(completion, cfg.actions, cfg.limits).as_vector()
        self.restore(start)
        episode = self.env.episode
        before = float(np.linalg.norm(self.env.world.pose[:2] - episode.goal_xy))
        ended, info = False, {"is_success": False}
        for _ in range(self.settings.hold_steps):
            _, _, terminated, truncated, info = self.env.step(command)
            if terminated or truncated:
                ended = True
                break
        after = float(np.linalg.norm(self.env.world.pose[:2] - episode.goal_xy))
        reach = cfg.limits.vx * self.settings.hold_steps / cfg.control_fps
        progress = float(np.clip((before - after) / reach, -1.0, 1.0))
        return Outcome(float(ended and bool(info.get("is_success", False))), progress, ended)

    def generate_fn(self, model: Any, tokenizer: Any, batch: PromptBatch, cfg: GRPOConfig) -> Groups:
        """`train_grpo`'s hook: N completions per start (one generate call), then one rollout each."""
        groups = generate_groups(model, tokenizer, batch, cfg)
        outcomes = [self.rollout(start, text) for start, text in zip(groups.reward_columns["start"], groups.completions)]
        columns = {**groups.reward_columns, "success": [o.success for o in outcomes], "progress": [o.progress for o in outcomes]}
        return groups._replace(reward_columns=columns)

    def close(self) -> None:
        self.env_pool.close()


def require_one_frame(config: Any) -> None:
    """Refuse a policy that reads past frames: the online mode's starts hand it one frame."""
    if config.num_frames > 1:
        raise ValueError(
            f"the policy reads {config.num_frames} past frames (num_frames), but the online mode's starts hold one; "
            "use --mode offline, visited, mixed or episodes (the dataset's frames, the visited states and whole episodes carry the history)"
        )


def env_for_policy(config: Any, suite: str, task: str, image_size: int | None = None) -> MobileVLAEnv:
    """A `MobileVLAEnv` of `suite` / `task` ("vln" for the VLN suite) that renders what the policy with
    `config` reads: its RGB size (unless `image_size`), its point count, its control rate."""
    from lerobot_mobilevla.envs import MobileVLAEnv

    features = config.input_features or {}
    rgb = features.get(config.resolved_rgb_key)
    points = features.get(config.points_key)
    return MobileVLAEnv(suite=suite, task=task, image_size=image_size or (int(rgb.shape[-1]) if rgb is not None else 128),
                        num_points=int(points.shape[0]) if points is not None else 256, fps=int(config.control_fps))


class EnvPool:
    """The envs of a closed-loop world, made on first use (`env_for_policy`) and kept for the world's life.

    `take(tasks)` -> one env per entry of `tasks`, all distinct: the j-th entry naming a task gets that task's
    j-th env, so a call that names one task several times (several starts or slots of it) gives each its own,
    and the same call gives the same envs every time."""

    def __init__(self, config: Any, suite: str, image_size: int | None = None) -> None:
        self.config, self.suite, self.image_size = config, suite, image_size
        self.envs: dict[tuple[str, int], MobileVLAEnv] = {}

    def take(self, tasks: list[str]) -> list[MobileVLAEnv]:
        taken, seen = [], Counter()
        for task in tasks:
            key = (task, seen[task])
            seen[task] += 1
            if key not in self.envs:
                self.envs[key] = env_for_policy(self.config, self.suite, task, self.image_size)
            taken.append(self.envs[key])
        return taken

    def close(self) -> None:
        for env in self.envs.values():
            env.close()


def env_observations_to_batch(observations: list[dict], instructions: list[str], depth_unit: str, use_points: bool,
                              past_rgb: list[np.ndarray | None] | None = None) -> dict:
    """B `MobileVLAEnv` observations + instructions -> the batch `lerobot-eval` would hand the policy's
    preprocessor (LeRobot's `preprocess_observation`, then our env processor's depth step).

    `past_rgb`: per observation its (T, H, W, 3) uint8 frames, oldest first, the current one last (a policy
    with `num_frames = T`): the batch's RGB is then (B, T, 3, H, W) in [0, 1], as training reads it. Entries
    that are None (`EpisodeFrames.past()` of a policy without past frames), or no list, give the current frame
    alone; a mix of rows with and without past frames is refused."""
    from lerobot.envs.utils import preprocess_observation
    from lerobot.utils.constants import OBS_IMAGES

    from lerobot_mobilevla.envs.configs import MobileVLADepthProcessorStep

    given = [] if past_rgb is None else [p is not None for p in past_rgb]
    if any(given) and not all(given):
        raise ValueError(f"past_rgb: {given.count(False)} of {len(given)} rows have no past frames; expected all or none")
    past_rgb = past_rgb if any(given) else None
    # (B, T, H, W, 3): T = 1 without past frames; converted as one batch of B * T images
    frames = np.stack(past_rgb) if past_rgb is not None else np.stack([o["pixels"]["rgb"] for o in observations])[:, None]
    stacked = {
        "pixels": {"rgb": frames.reshape(-1, *frames.shape[2:])},
        "depth": np.stack([o["depth"] for o in observations]).astype(np.float32),
        "agent_pos": np.stack([o["agent_pos"] for o in observations]).astype(np.float32),
    }
    if use_points:
        stacked["points"] = np.stack([o["points"] for o in observations]).astype(np.float32)
    batch = MobileVLADepthProcessorStep(unit=depth_unit).observation(preprocess_observation(stacked))
    if past_rgb is not None:
        key = f"{OBS_IMAGES}.rgb"  # LeRobot's name for pixels["rgb"]
        batch[key] = batch[key].view(*frames.shape[:2], *batch[key].shape[1:])
    batch["task"] = list(instructions)
    return batch


def success_reward(prompts, completions, success, **_) -> list[float]:
    """1.0 where the rollout ended the episode successfully (`info["is_success"]`), else 0.0."""
    return [float(s) for s in success]


def progress_reward(prompts, completions, progress, **_) -> list[float]:
    """The rollout's progress towards the episode's goal in [-1, 1] (see the module docstring)."""
    return [float(p) for p in progress]


#: The online mode's reward functions by name (config `rewards` switches them, as offline).
ONLINE_REWARD_FUNCTIONS = {"success": success_reward, "progress": progress_reward, "format": format_reward}
