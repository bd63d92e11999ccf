"""Gymnasium envs over `MobileVLAWorld`: `MobileVLA/Quard-v0` (kwarg `task`) and `MobileVLA/VLN-v0`.

Observation (what LeRobot's `preprocess_observation` maps, see `configs.py`):
- `pixels`: {"rgb": (H, W, 3) uint8}                 -> observation.images.rgb
- `depth`: (H, W, 1) float32 metres                  -> observation.depth, moved by the env processor
  to observation.images.depth (LeRobot's preprocess only takes uint8 images under `pixels`)
- `points`: (N, 3) float32 metres, robot frame       -> observation.points
- `agent_pos`: (5,) float32 `world.STATE_NAMES`      -> observation.state
Action: `[vx m/s, vy m/s, wz rad/s, action_id]`; action `stop` ends the episode (terminated), the task's
time limit truncates it. `info["is_success"]` is the task's success at the end of an episode and False
before; VLN episodes also report `info["vln_metrics"]` (NE, OS, SR, SPL, nDTW, SDTW) at the end.
`snapshot()` / `restore(snapshot)` save and put back the exact state of an episode (no replay), for
search and online RL from many starts. With `episode_log` set, each finished episode that was reset with an
explicit seed appends one JSON line
(`episode_record`) to that file, so the per-episode results survive `lerobot-eval`, which keeps only success.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from lerobot_mobilevla import metrics
from lerobot_mobilevla.cot import safe_command

from .camera import CameraSpec
from .episode import Episode, segments_cross
from .expert import wrap_angle
from .quard import TIME_LIMIT_S, check_task, make_quard_episode, quard_success
from .scene import occupancy_grid
from .vln import make_vln_episode
from .world import STATE_NAMES, MobileVLAWorld, WorldConfig, WorldSnapshot

SUITES = ("quard", "vln")
VLN_TIME_LIMIT_S = 60.0


def make_episode(suite: str, task: str, seed: int) -> Episode:
    """A deterministic episode of `suite` ("quard" with one of QUARD_TASKS, or "vln") for `seed`."""
    if suite == "quard":
        return make_quard_episode(task, seed)
    if suite == "vln":
        return make_vln_episode(seed)
    raise ValueError(f"unknown suite {suite!r}; valid suites: {', '.join(SUITES)}")


@dataclass(frozen=True)
class EnvSnapshot:
    """An episode's exact state: its seed (the scene), the world's state and the env's own bookkeeping."""

    seed: int
    world: WorldSnapshot
    steps: int
    crossed: bool
    path: tuple[np.ndarray, ...]


class MobileVLAEnv(gym.Env):
    """One MuJoCo world, one episode generator. See the module docstring for spaces and signals."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        suite: str = "quard",
        task: str = "go_to",
        image_size: int = 128,
        fovy_deg: float = 90.0,
        num_points: int = 256,
        fps: int = 10,
        episode_steps: int | None = None,
        backend: str = "kinematic",
        render_mode: str = "rgb_array",
        episode_log: str | None = None,
    ):
        if suite not in SUITES:
            raise ValueError(f"unknown suite {suite!r}; valid suites: {', '.join(SUITES)}")
        self.suite = suite
        self.task = check_task(task) if suite == "quard" else "vln"
        self.config = WorldConfig(
            camera=CameraSpec(width=image_size, height=image_size, fovy_deg=fovy_deg),
            num_points=num_points, fps=fps, backend=backend,
        )
        self.world = MobileVLAWorld(self.config)
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": fps}
        limit_s = VLN_TIME_LIMIT_S if suite == "vln" else TIME_LIMIT_S[self.task]
        self._max_episode_steps = int(episode_steps or math.ceil(limit_s * fps))
        lim = self.config.limits
        n_act = len(self.config.actions)
        self.action_space = gym.spaces.Box(
            low=np.array([-lim.vx, -lim.vy, -lim.wz, 0], dtype=np.float32),
            high=np.array([lim.vx, lim.vy, lim.wz, n_act - 1], dtype=np.float32),
        )
        h = w = image_size
        self.observation_space = gym.spaces.Dict({
            "pixels": gym.spaces.Dict({"rgb": gym.spaces.Box(0, 255, (h, w, 3), np.uint8)}),
            "depth": gym.spaces.Box(0.0, self.config.camera.max_depth_m, (h, w, 1), np.float32),
            "points": gym.spaces.Box(-np.inf, np.inf, (num_points, 3), np.float32),
            "agent_pos": gym.spaces.Box(-np.inf, np.inf, (len(STATE_NAMES),), np.float32),
        })
        self.episode: Episode | None = None
        self._steps = 0
        self.episode_log = episode_log
        self._seeded = False

    # ----- LeRobot's hooks -----
    @property
    def task_description(self) -> str:
        """The instruction of the current episode (LeRobot reads it as the `task` string)."""
        return self.episode.instruction if self.episode is not None else ""

    @property
    def intrinsics(self) -> dict[str, float]:
        return self.world.intrinsics

    # ----- gym API -----
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        episode_seed = int(seed) if seed is not None else int(self.np_random.integers(0, 2**31 - 1))
        self.episode = make_episode(self.suite, self.task, episode_seed)
        self._seeded = seed is not None  # autoresets (no seed) are not logged
        obs = self.world.load(self.episode.layout)
        self._steps = 0
        self._crossed = False
        self._path = [self.world.pose[:2].copy()]
        self._geodesic = None
        if self.suite == "vln":
            grid = occupancy_grid(self.episode.layout, self.config.body)
            self._geodesic = metrics.GeodesicField(grid, self.episode.goal_xy)
        return self._obs(obs), {"is_success": False, "task": self.task}

    def step(self, action):
        if self.episode is None:
            raise RuntimeError("call reset() before step()")
        cmd = safe_command(action, self.config.actions, self.config.limits)
        prev_xy = self.world.pose[:2].copy()
        obs = self.world.step(cmd)
        xy = self.world.pose[:2].copy()
        self._path.append(xy)
        gate = self.episode.gate
        if gate is not None and segments_cross(prev_xy, xy, gate[0], gate[1]):
            self._crossed = True
        self._steps += 1
        called_stop = self.config.actions[int(cmd[3])] == "stop"
        terminated = bool(called_stop)
        truncated = bool(not terminated and self._steps >= self._max_episode_steps)
        info = {"is_success": False, "task": self.task}
        if terminated or truncated:
            info.update(self._final_info(called_stop))
            if self.episode_log and self._seeded:
                self._append_episode_record(info, called_stop)
        reward = 1.0 if info["is_success"] else 0.0
        return self._obs(obs), reward, terminated, truncated, info

    def success_if_stopped(self) -> bool:
        """Whether calling `stop` now would end the episode as a success (the task's own check, read only)."""
        if self.episode is None:
            raise RuntimeError("call reset() before success_if_stopped()")
        return bool(self._final_info(True)["is_success"])

    def goal_distance(self) -> float:
        """The body's distance to the episode's goal point `goal_xy` (m; the task's success radius is about it,
        or about its target landmark, see `quard_success`)."""
        if self.episode is None:
            raise RuntimeError("call reset() before goal_distance()")
        return float(np.linalg.norm(self.world.pose[:2] - self.episode.goal_xy))

    def target_in_view(self) -> bool:
        """Whether the episode's target (its landmark; the goal point where it has none) lies within the
        camera's horizontal field of view from the current pose (square frames: horizontal = vertical fovy)."""
        if self.episode is None:
            raise RuntimeError("call reset() before target_in_view()")
        target = self.episode.landmarks.get(self.episode.target_phrase, self.episode.goal_xy)
        return abs(self._bearing_to(target)) <= math.radians(self.config.camera.fovy_deg) / 2

    def goal_bearing_deg(self) -> float:
        """The bearing of the goal point `goal_xy` from the body's heading (degrees, left positive, in
        [-180, 180]): the quantity the step-level CoT states beside `goal_distance`."""
        if self.episode is None:
            raise RuntimeError("call reset() before goal_bearing_deg()")
        return math.degrees(self._bearing_to(self.episode.goal_xy))

    def _bearing_to(self, xy) -> float:
        """The bearing of the point `xy` (2,) m from the body's heading (rad, left positive)."""
        x, y, yaw = self.world.pose
        return wrap_angle(math.atan2(float(xy[1]) - y, float(xy[0]) - x) - yaw)

    def snapshot(self) -> EnvSnapshot:
        """The current episode's state, for `restore` (also after episodes of other seeds ran)."""
        if self.episode is None:
            raise RuntimeError("call reset() before snapshot()")
        # the path's points are never changed in place: the snapshot can share them
        return EnvSnapshot(int(self.episode.seed), self.world.snapshot(), self._steps, self._crossed, tuple(self._path))

    def restore(self, snapshot: EnvSnapshot) -> dict:
        """Go back to `snapshot` (resetting to its seed's scene first when another episode is loaded).
        -> the observation there; stepping on is exactly as from the original state."""
        if self.episode is None or int(self.episode.seed) != snapshot.seed:
            self.reset(seed=snapshot.seed)
        obs = self.world.restore(snapshot.world)
        self._steps, self._crossed = snapshot.steps, snapshot.crossed
        self._path = list(snapshot.path)
        return self._obs(obs)

    def render(self):
        """The last egocentric RGB frame (H, W, 3) uint8 (no extra render)."""
        if self.world.last_observation is None:
            return np.zeros((self.config.camera.height, self.config.camera.width, 3), np.uint8)
        return self.world.last_observation["rgb"]

    def close(self):
        self.world.close()

    # ----- internals -----
    def _obs(self, obs: dict[str, np.ndarray]) -> dict:
        return {
            "pixels": {"rgb": obs["rgb"]},
            "depth": obs["depth"][..., None],
            "points": obs["points"],
            "agent_pos": obs["state"],
        }

    def episode_record(self, info: dict, called_stop: bool) -> dict:
        """One finished episode as plain JSON data: suite, task, seed, steps, called_stop, is_success,
        goal_distance_m (where it ended, see `goal_distance`) and `vln_metrics` for VLN."""
        assert self.episode is not None
        record = {"suite": self.suite, "task": self.task, "seed": int(self.episode.seed), "steps": self._steps,
                  "called_stop": bool(called_stop), "is_success": bool(info["is_success"]),
                  "goal_distance_m": round(self.goal_distance(), 3)}
        if "vln_metrics" in info:
            record["vln_metrics"] = {k: float(v) for k, v in info["vln_metrics"].items()}
        return record

    def _append_episode_record(self, info: dict, called_stop: bool) -> None:
        # one O_APPEND write per line: whole lines even when several env processes share the file
        line = (json.dumps(self.episode_record(info, called_stop)) + "\n").encode()
        fd = os.open(self.episode_log, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            os.write(fd, line)
        finally:
            os.close(fd)

    def _final_info(self, called_stop: bool) -> dict:
        ep = self.episode
        assert ep is not None
        if self.suite == "quard":
            ok = quard_success(ep, self.world.pose, self._crossed, self.world.touched, self.world.ball_position)
            return {"is_success": ok}
        assert self._geodesic is not None and ep.reference_path is not None
        m = metrics.vln_episode_metrics(np.array(self._path), ep.reference_path, self._geodesic, called_stop)
        return {"is_success": bool(m["SR"] > 0.5), "vln_metrics": m}
