"""Run the scripted expert through a gym env episode: the loop shared by the dataset generator, the
benchmarks and the tests. Yields one record per control step.

With a `TurnPerturbation` the body does not quite do what the expert says (DART, Laskey et al. 2017): now and
then, for 0.5-1.5 s, a constant offset is added to the turn rate the env executes, while each record keeps the
expert's own command for the state it is in, so the dataset holds the expert's recovery from headings it never
takes by itself (the states a policy's own errors lead to), with the expert's labels and its rate of stops."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

from lerobot_mobilevla.cot import DEFAULT_ACTIONS

from .expert import MAX_YAW_RATE, ScriptedExpert
from .gym_env import EnvSnapshot, MobileVLAEnv


@dataclass
class StepRecord:
    """The observation the expert acted on, its command, its facts, what the step returned, and (when asked
    for) the env's snapshot of the moment the expert acted in (`MobileVLAEnv.restore` goes back to it)."""

    observation: dict
    action: np.ndarray  # (4,) float32
    facts: dict
    terminated: bool
    truncated: bool
    info: dict
    snapshot: EnvSnapshot | None = None
    executed: np.ndarray | None = None  # (4,) float32: what the env was given, when a perturbation changed it


#: the random stream of an episode's perturbation: numpy's generator seeded with [episode seed, this]
PERTURBATION_STREAM = 11
#: labels whose executed turn rate a perturbation offsets (a stop or an unload is executed as labelled)
PERTURBED_LABELS = ("move", "crawl")


@dataclass(frozen=True)
class TurnPerturbation:
    """Segments of a constant turn-rate offset on the executed command. `rate`: the chance that a control step
    with no segment running starts one; each lasts `min_steps`-`max_steps` control steps (10 Hz) with an offset
    drawn uniformly in +-`max_wz` rad/s; the executed turn rate stays within the expert's `MAX_YAW_RATE`."""

    rate: float
    max_wz: float = 0.6
    min_steps: int = 5
    max_steps: int = 15

    def __post_init__(self) -> None:
        if not 0.0 <= self.rate <= 1.0:
            raise ValueError(f"perturbation rate {self.rate}: expected a probability in [0, 1]")
        if not (self.max_wz > 0 and 1 <= self.min_steps <= self.max_steps):
            raise ValueError(f"perturbation {self}: expected max_wz > 0 and 1 <= min_steps <= max_steps")


class _Perturber:
    """One episode's perturbation segments, drawn from `rng` as the steps come."""

    def __init__(self, perturbation: TurnPerturbation, rng: np.random.Generator) -> None:
        self.p, self.rng, self.left, self.offset = perturbation, rng, 0, 0.0

    def executed(self, label: np.ndarray) -> np.ndarray:
        """The command the env executes for the expert's `label` (4,) [vx, vy, wz, action id]."""
        if self.left == 0 and self.rng.random() < self.p.rate:
            self.left = int(self.rng.integers(self.p.min_steps, self.p.max_steps + 1))
            self.offset = float(self.rng.uniform(-self.p.max_wz, self.p.max_wz))
        if self.left == 0:
            return label
        self.left -= 1
        if DEFAULT_ACTIONS[int(label[3])] not in PERTURBED_LABELS:
            return label
        wz = np.float32(np.clip(float(label[2]) + self.offset, -MAX_YAW_RATE, MAX_YAW_RATE))
        if wz == label[2]:  # already turning at the limit the offset pushes toward
            return label
        out = label.copy()
        out[2] = wz
        return out


def turn_perturber(perturbation: TurnPerturbation | None, seed: int) -> Callable[[np.ndarray], np.ndarray]:
    """The episode of `seed`'s map from the expert's label (4,) to the command the env executes: its turn-rate
    segments (drawn from the episode's own stream, `PERTURBATION_STREAM`), or the label itself (the same object)
    without a perturbation or at rate 0."""
    if perturbation is None or perturbation.rate == 0:
        return lambda label: label
    return _Perturber(perturbation, np.random.default_rng([seed, PERTURBATION_STREAM])).executed


def expert_rollout(env: MobileVLAEnv, seed: int, with_snapshots: bool = False,
                   perturbation: TurnPerturbation | None = None) -> Iterator[StepRecord]:
    """Reset `env` with `seed` and let the expert act until the episode ends (`with_snapshots`: each record
    also holds the env's snapshot before its step; `perturbation`: the env executes the expert's command with
    its turn-rate segments, the record keeps the expert's)."""
    obs, _ = env.reset(seed=seed)
    assert env.episode is not None
    expert = ScriptedExpert(env.episode, env.world)
    execute = turn_perturber(perturbation, seed)
    while True:
        snapshot = env.snapshot() if with_snapshots else None
        action = expert.act()
        facts = expert.facts()
        executed = execute(action)
        next_obs, _, terminated, truncated, info = env.step(executed)
        yield StepRecord(obs, action, facts, terminated, truncated, info, snapshot,
                         None if executed is action else executed)
        if terminated or truncated:
            return
        obs = next_obs
