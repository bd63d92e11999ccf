"""What every episode generator returns: the scene, the instruction and the privileged facts about them.

`Episode` is plain data. The gym env shows the policy only `instruction`; the scripted expert and the CoT
writer read the rest (the target, the goal, the waypoints, the gate to cross).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .scene import Layout

SPEED_WORDS = {"slowly": 0.35, "normally": 0.55, "quickly": 0.8}  # m/s the expert uses for each word
DEFAULT_SPEED = SPEED_WORDS["normally"]


@dataclass
class Episode:
    """One procedurally generated episode (metres, radians, seconds)."""

    task: str
    seed: int
    layout: Layout
    instruction: str
    time_limit_s: float
    goal_xy: np.ndarray  # where the body should end
    speed: float = DEFAULT_SPEED
    target: str | None = None  # prop name of the target object
    target_phrase: str = ""  # how the instruction names it ("the red cube")
    gate: tuple[np.ndarray, np.ndarray] | None = None  # segment the body must cross (tunnel, bar)
    approach: np.ndarray | None = None  # where the expert lines up before a gate / a tray
    landmarks: dict[str, np.ndarray] = field(default_factory=dict)  # phrase -> xy, for instructions and CoT
    reference_path: np.ndarray | None = None  # (K, 2) planned path (VLN)
    extras: dict = field(default_factory=dict)


def segments_cross(p0: np.ndarray, p1: np.ndarray, q0: np.ndarray, q1: np.ndarray) -> bool:
    """True when segment p0-p1 properly intersects segment q0-q1 (2-D)."""

    def orient(a, b, c) -> float:
        return float((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]))

    d1, d2 = orient(q0, q1, p0), orient(q0, q1, p1)
    d3, d4 = orient(p0, p1, q0), orient(p0, p1, q1)
    return (d1 > 0) != (d2 > 0) and (d3 > 0) != (d4 > 0)
