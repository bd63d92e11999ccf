"""LeRobot configs of the sim robot and its teleoperators (registered on import of this package).

- `--robot.type=mobilevla_sim`: the MuJoCo quadruped of `lerobot_mobilevla.envs` as a LeRobot `Robot`.
- `--teleop.type=mobilevla_keyboard`: drive it from the keyboard (pynput, needs an X11 display).
- `--teleop.type=mobilevla_scripted`: the privileged scripted expert drives it (headless tests, demos).
- `--robot.type=unitree_go2`: a real Unitree Go2 in sport mode over DDS (`unitree_go2.py`).

The action of all three is LeKiwi's base keys plus the discrete action: `x.vel` (m/s, forward),
`y.vel` (m/s, left), `theta.vel` (**rad/s**, counter-clockwise; LeKiwi uses deg/s) and `action_id.pos`
(index in `lerobot_mobilevla.cot.DEFAULT_ACTIONS`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.cameras import CameraConfig
from lerobot.robots.config import RobotConfig
from lerobot.teleoperators.config import TeleoperatorConfig

from lerobot_mobilevla.envs.gym_env import VLN_TIME_LIMIT_S
from lerobot_mobilevla.envs.quard import QUARD_TASKS, TIME_LIMIT_S

SIM_TASKS = (*QUARD_TASKS, "vln")


def check_sim_task(task: str) -> str:
    """`task` if it is a QUARD task or `vln`; else a ValueError listing the valid ones."""
    if task not in SIM_TASKS:
        raise ValueError(f"--robot.task={task!r} is not a sim task; valid: {', '.join(SIM_TASKS)}")
    return task


def task_time_limit_s(task: str) -> float:
    """The episode time limit of `task` in seconds (QUARD limits; 60 s for vln)."""
    return VLN_TIME_LIMIT_S if check_sim_task(task) == "vln" else TIME_LIMIT_S[task]


@RobotConfig.register_subclass("mobilevla_sim")
@dataclass(kw_only=True)
class MobileVLASimRobotConfig(RobotConfig):
    """The MuJoCo quadruped as a LeRobot robot: one scene of `task` per recorded episode.

    Observations: `rgb` (H, W, 3) uint8 and `depth` (H, W, 1) uint16 millimetres from the egocentric camera
    (-> `observation.images.rgb` / `observation.images.depth`, the latter flagged `is_depth_map`), and the
    measured state `vx` (m/s), `vy` (m/s), `wz` (rad/s), `body_height` (m), `carrying` (0/1)
    (-> `observation.state`). Actions: `x.vel` m/s, `y.vel` m/s, `theta.vel` rad/s, `action_id.pos`.
    The instruction of the scene is logged on connect (pass it as `--dataset.single_task`) and printed by
    `python -m lerobot_mobilevla.robots.instruction --task <task> --seed <seed>`.
    """

    # A QUARD task (distinguish, go_to, go_avoid, go_through, crawl, unload) or vln.
    task: str = "go_to"
    # Seed of the first scene; episode k of a recording uses seed + k when new_scene_each_episode.
    seed: int = 0
    # false: every recorded episode restarts the same scene (so --dataset.single_task is its instruction);
    # true: episode k is a new scene (seed + k) with its own instruction, logged at its start.
    new_scene_each_episode: bool = False
    # Egocentric camera size (pixels, square) and vertical field of view (degrees).
    image_size: int = 128
    fovy_deg: float = 90.0
    # Control rate (Hz): each send_action advances the sim by 1 / fps s. Must equal --dataset.fps.
    fps: int = 10
    # Wall-clock length of a recorded episode (s): set it to --dataset.episode_time_s (with
    # --dataset.reset_time_s=0; a sim needs no manual reset). The first observation after it starts the
    # next episode's scene. None: the task's time limit (20 s QUARD, 15 s go_through/unload, 60 s vln).
    episode_time_s: float | None = None
    # JSONL file the robot appends one line to per command it receives: the action as received (its keys and
    # values), the command sent to the physics after safe_command, the scene, the body's pose [x m, y m, yaw
    # rad] and its distance to the scene's goal (m). None: no log.
    command_log: str | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        check_sim_task(self.task)
        if not 16 <= self.image_size <= 1024:
            raise ValueError(f"--robot.image_size={self.image_size} must be within 16..1024 pixels")
        if not 10.0 <= self.fovy_deg <= 170.0:
            raise ValueError(f"--robot.fovy_deg={self.fovy_deg} must be within 10..170 degrees")
        if self.fps <= 0:
            raise ValueError(f"--robot.fps={self.fps} must be positive")
        if self.episode_time_s is not None and self.episode_time_s <= 0:
            raise ValueError(f"--robot.episode_time_s={self.episode_time_s} must be positive (or unset)")

    @property
    def resolved_episode_time_s(self) -> float:
        return self.episode_time_s if self.episode_time_s is not None else task_time_limit_s(self.task)


@TeleoperatorConfig.register_subclass("mobilevla_keyboard")
@dataclass(kw_only=True)
class MobileVLAKeyboardTeleopConfig(TeleoperatorConfig):
    """Keyboard teleoperation of the sim quadruped (hold keys; needs pynput and an X11 display).

    Keys (none clash with lerobot-record's own arrows / Esc / n / r / q):
      W / S  forward / backward at `linear_speed` m/s      A / D  left / right at `lateral_speed` m/s
      J / L  turn left / right at `turn_rate` rad/s        C (held)  crawl (the moves above, body lowered)
      U      unload the carried ball                        space  stop: ends the episode (say "done")
      1 / 2 / 3 / 4  Go2 gestures hello / stretch / jump / dance
    No key held: `move` at zero velocity (stand still; the episode goes on).
    """

    # Keys (hold): W/S forward/backward, A/D left/right, J/L turn left/right, C crawl, U unload, space
    # stop (ends the episode), 1/2/3/4 gestures hello/stretch/jump/dance; none held: stand still.
    # lerobot-record keeps the arrows, Esc, n, r, q. Needs pynput and an X11 display.
    # W/S speed (m/s, <= 1.0):
    linear_speed: float = 0.5
    # Sideways speed while A/D is held (m/s, <= 0.5).
    lateral_speed: float = 0.3
    # Yaw rate while J/L is held (rad/s, <= 1.5).
    turn_rate: float = 0.8

    def __post_init__(self) -> None:
        for name, value, limit in (("linear_speed", self.linear_speed, 1.0), ("lateral_speed", self.lateral_speed, 0.5),
                                   ("turn_rate", self.turn_rate, 1.5)):
            if not 0.0 < value <= limit:
                raise ValueError(f"--teleop.{name}={value} must be within (0, {limit}] (cot.VelocityLimits)")


@TeleoperatorConfig.register_subclass("mobilevla_scripted")
@dataclass(kw_only=True)
class MobileVLAScriptedTeleopConfig(TeleoperatorConfig):
    """The privileged scripted expert of `lerobot_mobilevla.envs` drives a `mobilevla_sim` robot of the
    same process (lerobot-record); it replans whenever the robot starts a new scene."""

    # The --robot.id of the sim robot to drive; None: the only connected mobilevla_sim robot.
    robot_id: str | None = None


#: Our discrete actions that the Go2's sport mode plays as a one-shot gesture, and the SportClient
#: method each one calls (api ids: Hello 1016, Stretch 1017, FrontJump 1031, Dance1 1022).
GO2_GESTURE_APIS = {"hello": "Hello", "stretch": "Stretch", "jump": "FrontJump", "dance": "Dance1"}
GO2_CRAWL_MODES = ("refuse", "walk")


@RobotConfig.register_subclass("unitree_go2")
@dataclass(kw_only=True)
class UnitreeGo2Config(RobotConfig):
    """A real Unitree Go2 in sport mode over DDS (Unitree's SDK, `pip install '.[go2]'`).

    Observations: `STATE_NAMES` from `rt/sportmodestate` (-> `observation.state`; `carrying` is always
    0, the Go2 has no sensor for it), `rgb` from the Go2's front camera with `front_camera`, and one image
    per camera of `cameras` under the camera's name; a
    camera with `use_depth` (a RealSense) also gives `depth` (H, W, 1) uint16 millimetres. Name the colour
    camera `rgb` to match the policy's `observation.images.rgb`. Actions: as `mobilevla_sim`.
    """

    # DDS domain (the Go2 uses 0) and the network interface wired to the robot (e.g. "eth0"; "lo" for
    # the stand-in; None: Cyclone DDS picks one).
    domain_id: int = 0
    network_interface: str | None = None
    # Seconds the SDK waits for an answer (connect fails with SDK code 3102/3104 after it).
    timeout_s: float = 1.0
    # Rate (Hz) at which the latest move command is re-sent to the robot as sport `Move`.
    control_hz: float = 20.0
    # No fresh send_action for this many seconds -> StopMove (the robot stops walking, keeps standing).
    watchdog_s: float = 0.5
    # Velocity limits applied before sending (|vx|, |vy| m/s, |wz| rad/s); at most cot.DEFAULT_LIMITS.
    max_vx: float = 0.5
    max_vy: float = 0.3
    max_wz: float = 0.8
    # Gestures played on the robot (the others become StopMove); `jump` (FrontJump) only on purpose.
    allowed_gestures: list[str] = field(default_factory=lambda: ["hello", "stretch", "dance"])
    # `crawl`: the sport API has no lowered gait, so "refuse" (StopMove, logged) or "walk" (normal height).
    crawl: str = "refuse"
    # Log the sport calls instead of sending them (no DDS, no robot; state reads zeros).
    dry_run: bool = False
    cameras: dict[str, CameraConfig] = field(default_factory=dict)
    # The RGB-only fallback: the Go2's front camera through the SDK's video client as observation `rgb`
    # (a JPEG per get_observation, resized to front_camera_width x front_camera_height pixels).
    front_camera: bool = False
    front_camera_width: int = 640
    front_camera_height: int = 480

    def __post_init__(self) -> None:
        super().__post_init__()
        from lerobot_mobilevla.cot import DEFAULT_LIMITS

        if not 0 <= self.domain_id <= 232:
            raise ValueError(f"--robot.domain_id={self.domain_id} must be within 0..232 (DDS domains)")
        for name, value in (("timeout_s", self.timeout_s), ("control_hz", self.control_hz), ("watchdog_s", self.watchdog_s)):
            if not value > 0:
                raise ValueError(f"--robot.{name}={value} must be positive")
        for name, value, limit in (("max_vx", self.max_vx, DEFAULT_LIMITS.vx), ("max_vy", self.max_vy, DEFAULT_LIMITS.vy),
                                   ("max_wz", self.max_wz, DEFAULT_LIMITS.wz)):
            if not 0.0 <= value <= limit:
                raise ValueError(f"--robot.{name}={value} must be within [0, {limit}] (cot.DEFAULT_LIMITS)")
        unknown = sorted(set(self.allowed_gestures) - set(GO2_GESTURE_APIS))
        if unknown:
            raise ValueError(f"--robot.allowed_gestures has {unknown}; valid: {sorted(GO2_GESTURE_APIS)}")
        if self.crawl not in GO2_CRAWL_MODES:
            raise ValueError(f"--robot.crawl={self.crawl!r} is not one of {GO2_CRAWL_MODES}")
        if self.front_camera and "rgb" in self.cameras:
            raise ValueError("--robot.front_camera gives `rgb`; --robot.cameras has an `rgb` camera too: drop one")
        if self.front_camera and not (16 <= self.front_camera_width <= 4096 and 16 <= self.front_camera_height <= 4096):
            raise ValueError(f"--robot.front_camera_width/height={self.front_camera_width}x{self.front_camera_height} "
                             "must be within 16..4096 pixels")
        depth = [n for n, c in self.cameras.items() if getattr(c, "use_depth", False)]
        if len(depth) > 1:
            raise ValueError(f"--robot.cameras: at most one camera may set use_depth (it gives `depth`); got {depth}")
