"""Run the scripted expert through a gym env episode: the loop shared by the dataset generator, the
benchmarks and the tests. Yields one record per control step."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from .expert import ScriptedExpert
from .gym_env import MobileVLAEnv


@dataclass
class StepRecord:
    """The observation the expert acted on, its command, its facts, and what the step returned."""

    observation: dict
    action: np.ndarray  # (4,) float32
    facts: dict
    terminated: bool
    truncated: bool
    info: dict


def expert_rollout(env: MobileVLAEnv, seed: int) -> Iterator[StepRecord]:
    """Reset `env` with `seed` and let the expert act until the episode ends."""
    obs, _ = env.reset(seed=seed)
    assert env.episode is not None
    expert = ScriptedExpert(env.episode, env.world)
    while True:
        action = expert.act()
        facts = expert.facts()
        next_obs, _, terminated, truncated, info = env.step(action)
        yield StepRecord(obs, action, facts, terminated, truncated, info)
        if terminated or truncated:
            return
        obs = next_obs
