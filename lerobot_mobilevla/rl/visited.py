"""GRPO prompts from the states the CURRENT policy visits, labelled by the privileged expert (ours, beyond
the paper; DAgger's state distribution, Ross et al. 2011), rewarded by the paper's three offline rewards.

Why: offline GRPO scores completions on the expert's own frames, where the goal is mostly ahead and the
body on the planned path. In closed loop the policy drifts into states the expert never visits (the goal
far to one side, the stop point passed, a wall close by); the offline rewards never see them, and a
policy that hedges (wz = 0) on expert frames loses nothing there. Here the prompts are those states.

One round (B = `samples_per_step` slots; start i of round r is episode `seed + r * B + i` of task
`tasks[(r * B + i) mod len(tasks)]`):

1. Each slot's episode is run by the policy itself: a decision (decoded as the policy's config says, greedy
   unless it sets `do_sample`, or sampled at `rollout_temperature` where that is set; one batched
   `generate` for all slots still running) held for `hold_steps` control steps, until the episode ends (a
   `stop`, the time limit) or `max_decisions` decisions.
2. The scripted expert runs beside it: `ScriptedExpert.act()` at every control step keeps its stage machine
   in step with the world (a stage ends when the body reaches its target, whoever drove it there). At each
   decision the expert re-plans its A* path from where the body is; its command there is the ground truth
   (`velocity` [vx, vy, wz] m/s, m/s, rad/s and `action` label: the columns of `lerobot_mobilevla.rewards`),
   except where stopping now would already succeed (`MobileVLAEnv.success_if_stopped`: the task's own
   check, looser than the expert's 0.15 m arrival), which is labelled `stop` (`expert_label`).
3. `starts_per_episode` of each episode's decision states, drawn at random (with `only_target_in_view`,
   among those whose frame shows the target), become prompts, shuffled across slots; B per GRPO step, so
   one round feeds about `starts_per_episode` steps. The next round runs the policy as it is then. With
   `deciding_states_first`, the states that decide how an episode ends are drawn before the others: the
   decision whose `stop` ended it (a failed stop is labelled with the expert's move there), then the states
   where stopping would have succeeded (labelled `stop`), then the rest at random (`draw_states`). Random
   draws rarely pick them (about 1 state in 13 carries the stop label, one decision per episode is its stop),
   and a group of one state only has a reward spread where the policy hesitates between stopping and going.

`VisitedStateSource(policy, preprocessor, settings, samples_per_step, log_path=...)` is the `PromptSource`;
the group generation and the rewards are the offline mode's (`grpo.generate_groups`, `REWARD_FUNCTIONS`),
plus two opt-in rewards on what the reasoning says it sees (`VISITED_REWARD_FUNCTIONS`): each state keeps
the true goal geometry (`goal_distance` m, `goal_bearing_deg`), and the step-level reasoning states it
("The goal point is 2.4 m away, 16 degrees to my left", read by `envs.cot_text.stated_goal`):

    R_dist    = exp(-|d_stated - d_true| / STATED_DISTANCE_SCALE_M)
    R_bearing = exp(-|theta_stated - theta_true| / STATED_BEARING_SCALE_DEG)   (theta_true 0 within 5 degrees,
                                                                             as the CoT writes "straight ahead")

both 0 for a completion without the sentence. They reward the reasoning's grounding at the states the policy
reaches, where the supervised data never showed it the true distance (at its failed stops the reasoning
states the distance the expert stops at, 0.1-0.8 m by task, while they are about 2 m from the goal:
`scripts/visited_diagnosis.py`).
Each round appends one JSON line to `log_path`: its episodes, decisions, the policy's stops and successes
(the closed-loop record of the policy as it trains), the expert's stop labels, and the decision states
whose target lies outside the camera's view (`MobileVLAEnv.target_in_view`): there a policy reading one frame
cannot say which way to turn, so the expert's label is not learnable from it. A policy with past frames
(`num_frames > 1`) reads them here as `select_action` does (every control step's frame kept, the
`frame_stride`'s picks at a decision), and its prompts carry them (`VisitedState.past_rgb`).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lerobot_mobilevla import cot
from lerobot_mobilevla.rewards import REWARD_FUNCTIONS

from .grpo import PromptBatch
from .policy_bridge import observation_prompt_batch
from .rollouts import ClosedLoopSettings, EnvPool, EpisodeFrames, env_observations_to_batch


@dataclass
class VisitedSettings(ClosedLoopSettings):
    """The closed-loop world's settings (`suite`, `task`, `hold_steps`, `seed`, `image_size`, `max_decisions`)
    plus how many of an episode's decision states become prompts."""

    starts_per_episode: int = 8
    only_target_in_view: bool = False  # draw prompts only from states whose frame shows the target
    deciding_states_first: bool = False  # draw the policy's ending stop and the stop-labelled states first
    rollout_temperature: float | None = None  # sample the policy's own episodes at this temperature (None: its config's decoding)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.starts_per_episode < 1:
            raise ValueError(f"online starts_per_episode={self.starts_per_episode}: expected >= 1")
        if self.rollout_temperature is not None and not self.rollout_temperature > 0:
            raise ValueError(f"online rollout_temperature={self.rollout_temperature}: expected > 0 (or null: "
                             "decode as the policy's config says)")


@dataclass
class VisitedState:
    """A decision state of the policy's own episode and the expert's command there."""

    observation: dict
    instruction: str
    expert_command: np.ndarray  # (4,) [vx, vy, wz, action_id], within the policy's limits
    task: str
    seed: int
    decision: int  # index of the decision in its episode
    target_in_view: bool = True  # the target within the camera's field of view (`MobileVLAEnv.target_in_view`)
    policy_command: np.ndarray | None = None  # (4,) the command the policy sent from this state
    past_rgb: np.ndarray | None = None  # (T, H, W, 3) uint8 frames the policy read here, oldest first (num_frames > 1)
    ended_by_stop: bool = False  # the policy's `stop` from this state ended the episode
    goal_distance: float = float("nan")  # the body's true distance to the goal point here (m)
    goal_bearing_deg: float = float("nan")  # the goal point's true bearing here (degrees, left positive)
    reasoning: str = ""  # the reasoning the policy wrote for `policy_command`

    @property
    def expert_action_id(self) -> int:
        """The index of the expert's discrete action here in the policy's `actions`."""
        return int(round(float(self.expert_command[3])))


STATED_DISTANCE_SCALE_M = 1.0  # R_dist falls to 1/e at a 1 m error in the stated goal distance
STATED_BEARING_SCALE_DEG = 30.0  # R_bearing falls to 1/e at a 30-degree error in the stated bearing
STRAIGHT_AHEAD_DEG = 5.0  # the CoT writes "straight ahead" (bearing 0) within this


def stated_distance_reward(prompts, completions, goal_distance, **_) -> list[float]:
    """R_dist per completion: exp(-|d_stated - d_true| / STATED_DISTANCE_SCALE_M); 0 where the reasoning
    states no goal distance. `goal_distance`: the state's true distance (m) per completion."""
    from lerobot_mobilevla.envs.cot_text import stated_goal

    stated = [stated_goal(cot.completion_text(c)) for c in completions]
    return [0.0 if g is None else math.exp(-abs(g[0] - float(d)) / STATED_DISTANCE_SCALE_M)
            for g, d in zip(stated, goal_distance, strict=True)]


def stated_bearing_reward(prompts, completions, goal_bearing_deg, **_) -> list[float]:
    """R_bearing per completion: exp(-|theta_stated - theta_true| / STATED_BEARING_SCALE_DEG), angles in degrees
    (the difference wrapped to [-180, 180], theta_true 0 within STRAIGHT_AHEAD_DEG); 0 where the reasoning
    states no bearing."""
    from lerobot_mobilevla.envs.cot_text import stated_goal

    stated = [stated_goal(cot.completion_text(c)) for c in completions]
    return [0.0 if g is None else math.exp(-bearing_error_deg(g[1], float(t)) / STATED_BEARING_SCALE_DEG)
            for g, t in zip(stated, goal_bearing_deg, strict=True)]


def bearing_error_deg(stated_deg: float, true_deg: float) -> float:
    """|stated - true| bearing in degrees, wrapped to [0, 180], the true bearing read as 0 within
    STRAIGHT_AHEAD_DEG (where the CoT writes "straight ahead")."""
    truth = 0.0 if abs(true_deg) < STRAIGHT_AHEAD_DEG else true_deg
    return abs((stated_deg - truth + 180.0) % 360.0 - 180.0)


#: The visited mode's reward functions by name, in log order: the paper's three and the two opt-in rewards on the
#: reasoning's stated goal geometry.
VISITED_REWARD_FUNCTIONS = {**REWARD_FUNCTIONS, "stated_distance": stated_distance_reward,
                            "stated_bearing": stated_bearing_reward}


def expert_label(env: Any, expert: Any, actions: list[str], limits: Any) -> np.ndarray:
    """The ground-truth command at the env's current state -> (4,) [vx, vy, wz, action_id]: `stop` where
    stopping now succeeds, else the expert's command after re-planning from where the body is."""
    if env.success_if_stopped():
        expert.act()  # the expert's stage machine still sees this step
        return np.array(cot.stop_command(actions).as_vector(), dtype=np.float32)
    expert.path = None  # re-plan from where the policy has taken the body
    return np.asarray(cot.safe_command(expert.act().tolist(), actions, limits), dtype=np.float32)


def draw_states(states: list[VisitedState], count: int, stop_id: int, deciding_first: bool,
                rng: np.random.Generator) -> list[VisitedState]:
    """`count` of an episode's states without replacement (all of them if it has fewer). At random, or with
    `deciding_first` in this order: the state whose stop ended the episode, the states labelled `stop`
    (action id `stop_id`) in random order, then the others in random order."""
    count = min(count, len(states))
    if not deciding_first:
        return [states[i] for i in rng.choice(len(states), size=count, replace=False)]

    def rank(i: int) -> int:
        if states[i].ended_by_stop:
            return 0
        return 1 if states[i].expert_action_id == stop_id else 2

    order = sorted((int(i) for i in rng.permutation(len(states))), key=rank)  # stable: random within a rank
    return [states[i] for i in order[:count]]


@torch.no_grad()
def policy_decisions(policy: Any, preprocessor: Any, observations: list[dict], instructions: list[str],
                     past_rgb: list[np.ndarray | None] | None = None, decoding: dict | None = None) -> np.ndarray:
    """The policy's commands for B env observations (and their past frames, `past_rgb`, as
    `env_observations_to_batch` takes them) in one batched decision -> (B, 4), parsed and clamped by the CoT
    contract; decoded as its config says unless `decoding` overrides it (`predict_action_chunk`); the
    reasoning texts are left in `policy.last_reasoning`; the policy's train / eval mode is kept."""
    batch = env_observations_to_batch(observations, instructions, policy.config.depth_unit, policy.config.has_points_input,
                                      past_rgb)
    was_training = policy.training
    try:
        commands = policy.predict_action_chunk(preprocessor(batch), decoding=decoding)[:, 0]
    finally:
        policy.train(was_training)
    return commands.cpu().numpy()


class VisitedStateSource:
    """Endless `PromptBatch`es of `samples_per_step` states the policy visits (see the module docstring)."""

    def __init__(self, policy: Any, preprocessor: Any, settings: VisitedSettings, samples_per_step: int,
                 first_round: int = 0, log_path: str | Path | None = None) -> None:
        self.policy, self.preprocessor, self.settings = policy, preprocessor, settings
        self.samples_per_step = samples_per_step
        self.use_points = policy.config.has_points_input
        self.round = first_round
        self.env_pool = EnvPool(policy.config, settings.suite, settings.image_size)
        self.rounds_log: list[dict] = []  # per round: episodes, decisions, policy stops and successes, expert stops
        self.log_path = Path(log_path) if log_path is not None else None

    def decide(self, observations: list[dict], instructions: list[str], past_rgb: list[np.ndarray] | None = None) -> np.ndarray:
        """`policy_decisions` for B env observations, sampled at `rollout_temperature` where that is set."""
        temperature = self.settings.rollout_temperature
        decoding = None if temperature is None else {"do_sample": True, "temperature": temperature}
        return policy_decisions(self.policy, self.preprocessor, observations, instructions, past_rgb, decoding)

    def run_round(self) -> list[VisitedState]:
        """Run one episode per slot with the current policy (lockstep), the expert beside it -> the
        `starts_per_episode` states drawn from each episode."""
        from lerobot_mobilevla.envs.expert import ScriptedExpert

        s, b, tasks = self.settings, self.samples_per_step, self.settings.tasks
        indices = [self.round * b + i for i in range(b)]
        slot_tasks = [tasks[i % len(tasks)] for i in indices]
        envs = self.env_pool.take(slot_tasks)
        observations = [env.reset(seed=s.seed + i)[0] for env, i in zip(envs, indices)]
        frames = [EpisodeFrames(self.policy.config) for _ in range(b)]
        for j in range(b):
            frames[j].seen(observations[j])
        experts = [ScriptedExpert(env.episode, env.world) for env in envs]
        running = [True] * b
        visited: list[list[VisitedState]] = [[] for _ in range(b)]
        policy_stops = successes = out_of_view = 0
        for decision in range(s.max_decisions):
            live = [j for j in range(b) if running[j]]
            if not live:
                break
            pasts = {j: frames[j].past() for j in live}
            for j in live:
                in_view = envs[j].target_in_view()
                out_of_view += int(not in_view)
                label = expert_label(envs[j], experts[j], self.policy.config.actions, self.policy.config.limits)
                visited[j].append(VisitedState(observations[j], envs[j].episode.instruction, label,
                                               slot_tasks[j], s.seed + indices[j], decision, in_view, past_rgb=pasts[j],
                                               goal_distance=envs[j].goal_distance(),
                                               goal_bearing_deg=envs[j].goal_bearing_deg()))
            commands = self.decide([observations[j] for j in live], [envs[j].episode.instruction for j in live],
                                   [pasts[j] for j in live])
            for j, command, reasoning in zip(live, commands, list(self.policy.last_reasoning), strict=True):
                visited[j][-1].policy_command = command
                visited[j][-1].reasoning = reasoning
                for step in range(s.hold_steps):
                    if step:
                        experts[j].act()  # keeps the expert's stages in step with the world
                    observations[j], _, terminated, truncated, info = envs[j].step(command)
                    frames[j].seen(observations[j])
                    if terminated or truncated:
                        running[j] = False
                        visited[j][-1].ended_by_stop = bool(terminated)
                        policy_stops += int(terminated)
                        successes += int(bool(info.get("is_success", False)))
                        break
        self.round += 1
        stop_id = self.policy.config.actions.index("stop")
        rng = np.random.default_rng((s.seed, self.round))  # a stream per round, independent of the rounds before
        drawn = []
        for states in visited:
            if s.only_target_in_view:  # out of view, one frame cannot tell which way the expert turns
                states = [state for state in states if state.target_in_view]
            drawn += draw_states(states, s.starts_per_episode, stop_id, s.deciding_states_first, rng)
        self.rounds_log.append({
            "round": self.round, "episodes": b, "decisions": sum(len(v) for v in visited),
            "expert_stops": sum(state.expert_action_id == stop_id for v in visited for state in v),
            "policy_stops": policy_stops, "successes": successes,
            "target_out_of_view": out_of_view,  # decision states whose target the single frame cannot show
            "drawn": len(drawn), "drawn_policy_stops": sum(state.ended_by_stop for state in drawn),
            "drawn_expert_stops": sum(state.expert_action_id == stop_id for state in drawn),
        })
        if self.log_path is not None:
            with self.log_path.open("a") as f:
                f.write(json.dumps(self.rounds_log[-1]) + "\n")
        rng.shuffle(drawn)
        return drawn

    def prompt_batch(self, states: list[VisitedState]) -> PromptBatch:
        """States -> the policy's preprocessed inputs -> `PromptBatch` with the paper's reward columns."""
        batch = env_observations_to_batch([v.observation for v in states], [v.instruction for v in states],
                                          self.policy.config.depth_unit, self.use_points, [v.past_rgb for v in states])
        actions = self.policy.config.actions
        columns = {"velocity": [[float(x) for x in v.expert_command[:3]] for v in states],
                   "action": [cot.action_label(v.expert_command[3], actions) for v in states],
                   "goal_distance": [float(v.goal_distance) for v in states],
                   "goal_bearing_deg": [float(v.goal_bearing_deg) for v in states]}
        return observation_prompt_batch(self.policy, self.preprocessor(batch), columns)

    def __iter__(self) -> Iterator[PromptBatch]:
        pool: list[VisitedState] = []
        while True:
            while len(pool) < self.samples_per_step:
                pool += self.run_round()
            batch, pool = pool[: self.samples_per_step], pool[self.samples_per_step:]
            yield self.prompt_batch(batch)

    def close(self) -> None:
        self.env_pool.close()
