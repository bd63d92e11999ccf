"""`MobileVLAWorld`: load a `Layout`, step it with `[vx, vy, wz, action_id]`, read RGB-D, points and state.

Usable without gymnasium (the sim robot for lerobot-record and the scripted expert use it directly):

    world = MobileVLAWorld(WorldConfig())
    obs = world.load(layout)                 # reset to layout.start; returns the first observation
    obs = world.step([0.5, 0.0, 0.0, 0])     # one control period (1 / fps seconds)
    obs["rgb"] (H, W, 3) uint8, obs["depth"] (H, W) float32 m, obs["points"] (N, 3) float32 m (robot frame),
    obs["state"] (5,) float32 = [vx m/s, vy m/s, wz rad/s, body_height m, carrying 0/1] (measured)
    snap = world.snapshot()                  # the exact state of the loaded layout ...
    obs = world.restore(snap)                # ... put back later (same layout), no replay

Commands go through `cot.safe_command` first (non-finite -> stop, velocities clamped to the limits).
Actions: `move` tracks the velocity; `stop` and the gestures (hello, stretch, jump, dance) stand still;
`crawl` tracks the velocity with the body lowered; `unload` tips the carried ball off the back.
Backends: "kinematic" (`body.py`, a velocity-tracking box at `physics_dt`) or "go2" (`go2_legged.py`, the
Menagerie Go2 walking under its ONNX policy at 50 Hz, physics at 0.0025 s; `crawl` walks at standing height,
logged once: the policy has no crouched gait).
"""

from __future__ import annotations

import importlib.util
import logging
import math
from dataclasses import dataclass, field

import mujoco
import numpy as np

from lerobot_mobilevla.cot import DEFAULT_ACTIONS, DEFAULT_LIMITS, VelocityLimits, safe_command

from .body import BodyConfig
from .camera import CameraSpec, RGBDRenderer, depth_to_points
from .scene import Layout, build_model

logger = logging.getLogger(__name__)
STATE_NAMES = ("vx", "vy", "wz", "body_height", "carrying")
BACKENDS = ("kinematic", "go2")
_MOVING_ACTIONS = ("move", "crawl")


@dataclass(frozen=True)
class WorldSnapshot:
    """The exact state of a loaded world: MuJoCo's integration state (`mjSTATE_INTEGRATION`: time, qpos, qvel,
    actuator and control values, the carry weld's on/off, warm start) plus what the world tracks itself."""

    physics: np.ndarray
    touched: frozenset[str]
    command: np.ndarray
    legs: tuple | None = None  # the legged Go2's controller state (backend "go2")


_SNAPSHOT_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION


@dataclass(frozen=True)
class WorldConfig:
    """Camera, body, point count, control rate and physics step of a world."""

    camera: CameraSpec = field(default_factory=CameraSpec)
    body: BodyConfig = field(default_factory=BodyConfig)
    num_points: int = 256
    fps: int = 10  # decisions per second; one `step` = 1 / fps seconds
    physics_dt: float = 0.01
    backend: str = "kinematic"
    actions: tuple[str, ...] = DEFAULT_ACTIONS
    limits: VelocityLimits = DEFAULT_LIMITS

    def __post_init__(self) -> None:
        if self.backend not in BACKENDS:
            raise ValueError(f"backend={self.backend!r} is not one of {BACKENDS}")
        if self.backend == "go2":
            from .go2_legged import POLICY_DT, go2_package_dir

            if importlib.util.find_spec("onnxruntime") is None:
                raise ModuleNotFoundError("backend='go2' needs onnxruntime: pip install '.[go2]'")
            go2_package_dir()
            ticks = 1.0 / (self.fps * POLICY_DT)
            if abs(ticks - round(ticks)) > 1e-6 or round(ticks) < 1:
                raise ValueError(f"backend='go2' runs its policy at {1 / POLICY_DT:.0f} Hz: fps={self.fps} must divide it")
        if not 1 <= self.num_points <= 65536:
            raise ValueError(f"num_points={self.num_points} must be within 1..65536")
        if self.fps <= 0 or self.physics_dt <= 0 or self.physics_dt * self.fps > 1.0:
            raise ValueError(f"fps={self.fps} and physics_dt={self.physics_dt} must give at least one physics step")

    @property
    def substeps(self) -> int:
        """Physics steps per control period (kinematic) or policy ticks per control period (go2)."""
        if self.backend == "go2":
            from .go2_legged import POLICY_DT

            return round(1.0 / (self.fps * POLICY_DT))
        return max(1, round(1.0 / (self.fps * self.physics_dt)))

    @property
    def timestep(self) -> float:
        """MuJoCo's step (s): physics_dt, or the legged Go2's fixed 0.0025 s."""
        if self.backend == "go2":
            from .go2_legged import PHYSICS_DT

            return PHYSICS_DT
        return self.physics_dt


class MobileVLAWorld:
    """One MuJoCo world; `load` a layout per episode, then `step` it. Rendering is lazy and reused."""

    def __init__(self, config: WorldConfig | None = None):
        self.config = config or WorldConfig()
        self.renderer = RGBDRenderer(self.config.camera)
        self.model: mujoco.MjModel | None = None
        self.data: mujoco.MjData | None = None
        self.layout: Layout | None = None
        self.touched: set[str] = set()  # names of props the body touched this episode
        self.last_observation: dict[str, np.ndarray] | None = None

    # ----- episode -----
    def load(self, layout: Layout) -> dict[str, np.ndarray]:
        """Build the layout's scene, put the robot at `layout.start`, return the first observation."""
        cfg = self.config
        self.model = build_model(layout, cfg.body, cfg.camera.fovy_deg, cfg.timestep, cfg.backend)
        self.data = mujoco.MjData(self.model)
        self.layout = layout
        m, d = self.model, self.data
        x, y, yaw = layout.start
        origin = np.zeros(3)  # the carrier's rest position in the model (the ball's offset is from it)
        if cfg.backend == "go2":
            from .go2_legged import LeggedGo2

            self._legs = LeggedGo2(m)
            self._legs.reset(d, x, y, yaw)
            self._robot_geoms = self._legs.geoms
            q = self._legs.base_qpos
            origin = m.qpos0[q : q + 3] - np.array([0.0, 0.0, d.qpos[q + 2]])
            self._crawl_warned = False
        else:
            self._legs = None
            self._jx, self._jy, self._jyaw, self._jz = (m.joint(n).qposadr[0] for n in ("x", "y", "yaw", "z"))
            self._vx, self._vy, self._vyaw = (m.joint(n).dofadr[0] for n in ("x", "y", "yaw"))
            self._act = {n: m.actuator(n).id for n in ("ax", "ay", "awz", "az")}
            self._robot_geoms = frozenset({m.geom("body_collision").id})
            d.qpos[self._jx], d.qpos[self._jy], d.qpos[self._jyaw] = x, y, yaw
        self._floor_geom = m.geom("floor").id
        self._carry_eq = m.equality("carry").id if layout.with_ball else -1
        if layout.with_ball:
            self._ball_qpos = m.joint("ball_free").qposadr[0]
            self._ball_qvel = m.joint("ball_free").dofadr[0]
            rel = m.qpos0[self._ball_qpos : self._ball_qpos + 3] - origin
            c, s = math.cos(yaw), math.sin(yaw)
            d.qpos[self._ball_qpos : self._ball_qpos + 3] = [x + c * rel[0] - s * rel[1], y + s * rel[0] + c * rel[1], rel[2]]
            d.qpos[self._ball_qpos + 3 : self._ball_qpos + 7] = [math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)]
            d.eq_active[self._carry_eq] = 1
        mujoco.mj_forward(m, d)
        self.start_qpos = d.qpos.copy()
        self.touched = set()
        self.command = np.array([0.0, 0.0, 0.0, float(cfg.actions.index("stop"))], dtype=np.float32)
        return self.observe()

    def step(self, command) -> dict[str, np.ndarray]:
        """Apply `[vx m/s, vy m/s, wz rad/s, action_id]` (robot frame) for one control period."""
        m, d = self._require()
        cfg = self.config
        cmd = safe_command(command, cfg.actions, cfg.limits)
        label = cfg.actions[int(cmd[3])]
        vx, vy, wz = (float(v) for v in cmd[:3]) if label in _MOVING_ACTIONS else (0.0, 0.0, 0.0)
        if label == "unload" and self.carrying:
            self._release_ball()
        self.command = cmd
        if self._legs is not None:
            if label == "crawl" and not self._crawl_warned:
                logger.warning("backend='go2': the Go2's locomotion policy has no crouched gait; crawl walks at standing height")
                self._crawl_warned = True
            for _ in range(cfg.substeps):
                self._legs.tick(d, np.array([vx, vy, wz]), self._record_contacts)
            mujoco.mj_forward(m, d)
            return self.observe()
        d.ctrl[self._act["az"]] = -cfg.body.crawl_drop if label == "crawl" else 0.0
        for _ in range(cfg.substeps):
            yaw = d.qpos[self._jyaw]
            c, s = math.cos(yaw), math.sin(yaw)
            d.ctrl[self._act["ax"]] = c * vx - s * vy
            d.ctrl[self._act["ay"]] = s * vx + c * vy
            d.ctrl[self._act["awz"]] = wz
            mujoco.mj_step(m, d)
            self._record_contacts()
        mujoco.mj_forward(m, d)  # positions of the new state (mj_step leaves them one substep behind qpos)
        return self.observe()

    def snapshot(self) -> WorldSnapshot:
        """The current state, restorable with `restore` while the same layout is loaded."""
        m, d = self._require()
        physics = np.empty(mujoco.mj_stateSize(m, _SNAPSHOT_SPEC))
        mujoco.mj_getState(m, d, physics, _SNAPSHOT_SPEC)
        legs = self._legs.get_state() if self._legs is not None else None
        return WorldSnapshot(physics, frozenset(self.touched), self.command.copy(), legs)

    def restore(self, snapshot: WorldSnapshot) -> dict[str, np.ndarray]:
        """Put back a `snapshot` of the loaded layout; stepping on from it is exactly as from the original.
        -> the observation there."""
        m, d = self._require()
        if snapshot.physics.shape != (mujoco.mj_stateSize(m, _SNAPSHOT_SPEC),):
            raise ValueError(f"snapshot of {snapshot.physics.shape[0]} values does not fit the loaded layout "
                             f"({mujoco.mj_stateSize(m, _SNAPSHOT_SPEC)}): load its layout first")
        mujoco.mj_setState(m, d, snapshot.physics, _SNAPSHOT_SPEC)
        mujoco.mj_forward(m, d)
        self.touched = set(snapshot.touched)
        self.command = snapshot.command.copy()
        if self._legs is not None and snapshot.legs is not None:
            self._legs.set_state(snapshot.legs)
        return self.observe()

    def observe(self) -> dict[str, np.ndarray]:
        """Render the egocentric camera and read the state (see the module docstring for shapes)."""
        m, d = self._require()
        cfg = self.config
        rgb, depth = self.renderer.render(m, d, "ego")
        cam = (cfg.body.camera_forward, 0.0, cfg.body.camera_up + self._height_offset())
        points = depth_to_points(depth, self.intrinsics, cam, cfg.num_points, cfg.camera.max_depth_m)
        self.last_observation = {"rgb": rgb, "depth": depth, "points": points, "state": self.state}
        return self.last_observation

    # ----- measured quantities -----
    @property
    def intrinsics(self) -> dict[str, float]:
        """fx, fy, cx, cy (pixels), width, height of the egocentric camera."""
        return self.config.camera.intrinsics()

    @property
    def pose(self) -> np.ndarray:
        """(x m, y m, yaw rad) in the world frame."""
        _, d = self._require()
        if self._legs is not None:
            return self._legs.pose(d)
        return np.array([d.qpos[self._jx], d.qpos[self._jy], d.qpos[self._jyaw]])

    @property
    def velocity(self) -> np.ndarray:
        """Measured (vx, vy) m/s in the robot frame and wz rad/s."""
        _, d = self._require()
        if self._legs is not None:
            return self._legs.velocity(d)
        yaw = d.qpos[self._jyaw]
        c, s = math.cos(yaw), math.sin(yaw)
        wx, wy = d.qvel[self._vx], d.qvel[self._vy]
        return np.array([c * wx + s * wy, -s * wx + c * wy, d.qvel[self._vyaw]])

    @property
    def body_height(self) -> float:
        """Height of the top of the body above the ground (m): config.body.height standing, lower crawling
        (the legged Go2: config.body.height plus the trunk's height change from standing)."""
        return float(self.config.body.height + self._height_offset())

    @property
    def carrying(self) -> bool:
        _, d = self._require()
        return self._carry_eq >= 0 and bool(d.eq_active[self._carry_eq])

    @property
    def ball_position(self) -> np.ndarray | None:
        """World (x, y, z) of the ball's centre, or None without a ball."""
        _, d = self._require()
        if self.layout is None or not self.layout.with_ball:
            return None
        return d.qpos[self._ball_qpos : self._ball_qpos + 3].copy()

    @property
    def state(self) -> np.ndarray:
        """`STATE_NAMES` values, float32 (5,)."""
        v = self.velocity
        return np.array([v[0], v[1], v[2], self.body_height, float(self.carrying)], dtype=np.float32)

    def close(self) -> None:
        self.renderer.close()

    # ----- internals -----
    def _require(self) -> tuple[mujoco.MjModel, mujoco.MjData]:
        if self.model is None or self.data is None:
            raise RuntimeError("MobileVLAWorld: call load(layout) before stepping or observing")
        return self.model, self.data

    def _height_offset(self) -> float:
        """The body's height now minus standing (m): the z slide, or the legged trunk's change."""
        _, d = self._require()
        return self._legs.trunk_z_offset(d) if self._legs is not None else float(d.qpos[self._jz])

    def _release_ball(self) -> None:
        """Switch the carry weld off and give the ball a backward, upward push (the body tips it off)."""
        m, d = self._require()
        d.eq_active[self._carry_eq] = 0
        yaw = self.pose[2]
        c, s = math.cos(yaw), math.sin(yaw)
        if self._legs is not None:
            wx, wy = d.qvel[self._legs.base_dof], d.qvel[self._legs.base_dof + 1]
        else:
            wx, wy = d.qvel[self._vx], d.qvel[self._vy]
        push_back, push_up = self.config.body.unload_push
        d.qvel[self._ball_qvel : self._ball_qvel + 3] = [wx - c * push_back, wy - s * push_back, push_up]

    def _record_contacts(self) -> None:
        m, d = self.model, self.data
        robot = self._robot_geoms
        for i in range(d.ncon):
            con = d.contact[i]
            if (con.geom1 in robot) != (con.geom2 in robot):
                other = con.geom2 if con.geom1 in robot else con.geom1
                name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, other)
                if name and other != self._floor_geom:
                    self.touched.add(name)
