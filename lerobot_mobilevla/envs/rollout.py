"""Run the scripted expert through a gym env episode: the loop shared by the dataset generator, the
benchmarks and the tests. Yields one record per control step."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from .expert import ScriptedExpert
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


def expert_rollout(env: MobileVLAEnv, seed: int, with_snapshots: bool = False) -> Iterator[StepRecord]:
    """Reset `env` with `seed` and let the expert act until the episode ends (`with_snapshots`: each record
    also holds the env's snapshot before its step)."""
    obs, _ = env.reset(seed=seed)
    assert env.episode is not None
    expert = ScriptedExpert(env.episode, env.world)
    while True:
        snapshot = env.snapshot() if with_snapshots else None
        action = expert.act()
        facts = expert.facts()
        next_obs, _, terminated, truncated, info = env.step(action)
        yield StepRecord(obs, action, facts, terminated, truncated, info, snapshot)
        if terminated or truncated:
            return
        obs = next_obs
