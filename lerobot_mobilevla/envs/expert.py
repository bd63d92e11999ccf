"""The privileged scripted expert: A* on the occupancy grid plus per-task logic; it solves every task.

It reads the world's true pose and the episode's privileged facts (target, gate, tray) and returns the
command `[vx, vy, wz, action_id]` rounded to 2 decimals (what a CoT answer carries). `phase` and `facts()`
describe what it is doing and why, for the CoT writer.

Stages: `goto` (follow an A* path), `face` (turn in place to a heading), `line` (follow a straight line
through a tunnel or under a bar, crawling under it), `reverse` (back up onto the tray), `unload`, `wait`
(let the ball land) and `stop`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from lerobot_mobilevla.cot import DEFAULT_ACTIONS

from .episode import Episode
from .planning import OccupancyGrid, simplify_path
from .scene import occupancy_grid
from .vln import room_name
from .world import MobileVLAWorld

PLAN_INFLATION_M = 0.3  # obstacles grown by about the body's half width plus a margin
MAX_YAW_RATE = 1.0  # rad/s the expert turns at
LOOKAHEAD_M = 0.6


def wrap_angle(a: float) -> float:
    """Angle in (-pi, pi]."""
    return (a + math.pi) % (2 * math.pi) - math.pi


@dataclass
class Stage:
    kind: str  # goto | face | line | reverse | unload | wait | stop
    target: np.ndarray | None = None  # xy goal of goto / line / reverse
    heading: float | None = None  # for face
    steps: int = 0  # for wait


class ScriptedExpert:
    """Plans once at construction; call `act()` once per control step with the world in its current state."""

    def __init__(self, episode: Episode, world: MobileVLAWorld):
        self.episode = episode
        self.world = world
        self.grid: OccupancyGrid = occupancy_grid(episode.layout, world.config.body)
        self.plan_grid = self.grid.inflated(PLAN_INFLATION_M)
        self.stages = self._stages()
        self.path: np.ndarray | None = None
        self.phase = self.stages[0].kind
        self.crawling = False
        self._stage_index = 0
        self._line_start: np.ndarray | None = None

    # ----- the plan -----
    def _stages(self) -> list[Stage]:
        ep = self.episode
        if ep.task in ("go_to", "go_avoid"):
            target = ep.landmarks[ep.target_phrase]
            start = np.array(ep.layout.start[:2])
            goal = target - 0.7 * (target - start) / max(np.linalg.norm(target - start), 1e-6)
            return [Stage("goto", goal), Stage("stop")]
        if ep.task == "distinguish":
            target = ep.landmarks[ep.target_phrase]
            return [Stage("goto", ep.goal_xy), Stage("face", target=target), Stage("stop")]
        if ep.task in ("go_through", "crawl"):
            assert ep.approach is not None
            d = ep.goal_xy - ep.approach
            return [Stage("goto", ep.approach), Stage("face", heading=math.atan2(d[1], d[0])), Stage("line", ep.goal_xy), Stage("stop")]
        if ep.task == "unload":
            assert ep.approach is not None
            away = ep.approach - ep.landmarks[ep.target_phrase]
            return [
                Stage("goto", ep.approach), Stage("face", heading=math.atan2(away[1], away[0])),
                Stage("reverse", ep.goal_xy), Stage("unload"), Stage("wait", steps=8), Stage("stop"),
            ]
        if ep.task == "vln":
            return [Stage("goto", ep.goal_xy), Stage("stop")]
        raise ValueError(f"the expert has no plan for task {ep.task!r}")

    @property
    def stage(self) -> Stage:
        return self.stages[self._stage_index]

    def _advance(self) -> None:
        self._stage_index = min(self._stage_index + 1, len(self.stages) - 1)
        self.path = None
        self._line_start = None

    # ----- one decision -----
    def act(self) -> np.ndarray:
        """The command for the world's current state, float32 (4,), rounded to 2 decimals."""
        for _ in range(len(self.stages)):
            cmd = self._stage_command()
            if cmd is not None:
                return np.round(np.asarray(cmd, dtype=np.float64), 2).astype(np.float32)
            self._advance()
        return self._command(0, 0, 0, "stop")

    def _command(self, vx: float, vy: float, wz: float, label: str) -> np.ndarray:
        self.phase = self.stage.kind
        self.crawling = label == "crawl"
        return np.array([vx, vy, wz, DEFAULT_ACTIONS.index(label)], dtype=np.float32)

    def _stage_command(self) -> np.ndarray | None:
        stage = self.stage
        x, y, yaw = self.world.pose
        xy = np.array([x, y])
        speed = self.episode.speed
        if stage.kind == "goto":
            if self.path is None:
                path = self.plan_grid.astar(xy, stage.target)
                if path is None:  # blocked: go straight and let the physics decide
                    path = np.array([xy, stage.target])
                self.path = simplify_path(np.vstack([xy, path[1:-1], stage.target]), 0.25)
            if np.linalg.norm(stage.target - xy) < 0.15:
                return None
            return self._pursue(xy, yaw, self.path, speed, "move")
        if stage.kind == "face":
            heading = stage.heading
            if heading is None:
                d = stage.target - xy
                heading = math.atan2(d[1], d[0])
            err = wrap_angle(heading - yaw)
            if abs(err) < math.radians(2.5):
                return None
            return self._command(0, 0, float(np.clip(2.0 * err, -MAX_YAW_RATE, MAX_YAW_RATE)), "move")
        if stage.kind == "line":
            if self._line_start is None:
                self._line_start = xy.copy()
            if np.linalg.norm(stage.target - xy) < 0.15:
                return None
            label = "move"
            if self.episode.task == "crawl":
                bar = self.episode.landmarks["the bar"]
                along = float(np.dot(xy - bar, (stage.target - self._line_start) / np.linalg.norm(stage.target - self._line_start)))
                label = "crawl" if -0.9 < along < 0.6 else "move"
            return self._pursue(xy, yaw, np.array([self._line_start, stage.target]), min(speed, 0.5), label)
        if stage.kind == "reverse":
            d = stage.target - xy
            back = -(math.cos(yaw) * d[0] + math.sin(yaw) * d[1])  # distance still to back up
            if back < 0.03:
                return None
            lateral = -math.sin(yaw) * d[0] + math.cos(yaw) * d[1]
            return self._command(-min(0.3, 1.5 * back + 0.05), float(np.clip(1.5 * lateral, -0.2, 0.2)), 0, "move")
        if stage.kind == "unload":
            if not self.world.carrying:
                return None
            return self._command(0, 0, 0, "unload")
        if stage.kind == "wait":
            if stage.steps <= 0:
                return None
            stage.steps -= 1
            return self._command(0, 0, 0, "move")
        return self._command(0, 0, 0, "stop")

    def _pursue(self, xy: np.ndarray, yaw: float, path: np.ndarray, speed: float, label: str) -> np.ndarray:
        """Pure pursuit: head for the path point LOOKAHEAD_M beyond the closest one; slow down to arrive."""
        seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
        s = np.concatenate([[0.0], np.cumsum(seg)])
        closest = int(np.argmin(np.linalg.norm(path - xy, axis=1)))
        s_target = min(s[closest] + LOOKAHEAD_M, s[-1])
        k = min(int(np.searchsorted(s, s_target)), len(path) - 1)
        aim = path[k]
        d = aim - xy
        err = wrap_angle(math.atan2(d[1], d[0]) - yaw)
        remaining = float(s[-1] - s[closest] + np.linalg.norm(path[closest] - xy))
        wz = float(np.clip(2.0 * err, -MAX_YAW_RATE, MAX_YAW_RATE))
        if abs(err) > 0.8:
            return self._command(0, 0, wz, label)
        vx = speed * max(0.0, math.cos(err)) * min(1.0, 0.3 + remaining)
        return self._command(vx, 0, wz, label)

    # ----- facts for the CoT writer -----
    def facts(self) -> dict:
        """True quantities behind the current decision (metres, degrees)."""
        x, y, yaw = self.world.pose
        xy = np.array([x, y])
        ep = self.episode
        goal = ep.goal_xy
        d = goal - xy
        bearing = math.degrees(wrap_angle(math.atan2(d[1], d[0]) - yaw))
        near_name, near_dist = None, math.inf
        for prop in ep.layout.props:
            if not prop.collide or prop.name.startswith(("target", "tray")):
                continue
            dist = float(np.linalg.norm(np.array(prop.pos[:2]) - xy))
            if dist < near_dist:
                near_name, near_dist = prop.name, dist
        return {
            "phase": self.phase,
            "goal_distance": float(np.linalg.norm(d)),
            "goal_bearing_deg": bearing,
            "nearest_obstacle": near_name,
            "nearest_obstacle_distance": near_dist,
            "carrying": self.world.carrying,
            "crawling": self.crawling,
            "stage_index": self._stage_index,
            "previous_phase": self.stages[self._stage_index - 1].kind if self._stage_index > 0 else None,
            "room": room_name(ep, xy),
            "num_stages": len(self.stages),
        }
