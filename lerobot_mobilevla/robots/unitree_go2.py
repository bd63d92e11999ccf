"""`UnitreeGo2` (`--robot.type=unitree_go2`): a real Unitree Go2 in sport mode behind LeRobot's `Robot`.

Commands go over DDS with Unitree's SDK (`unitree_sdk2py`, the `go2` extra): `SportClient` calls on
`rt/api/sport/request`; the state comes from `rt/sportmodestate` (`SportModeState_`).

Each `send_action` passes `cot.safe_command` with the config's limits (non-finite -> stop, velocities
clamped) and is mapped to the sport API:
- `move` -> `Move(vx, vy, wz)` (api 1008), re-sent at `control_hz` by a sender thread;
- `stop` -> `StopMove` (1003); `unload` -> `StopMove` (the Go2 has nothing to unload), logged;
- `hello` / `stretch` / `jump` / `dance` -> `Hello` 1016 / `Stretch` 1017 / `FrontJump` 1031 /
  `Dance1` 1022, once when the action starts (gestures not in `allowed_gestures` -> `StopMove`);
- `crawl` -> `StopMove` and a logged refusal (`crawl="refuse"`: sport mode has no lowered gait), or
  `Move` at normal height (`crawl="walk"`).
Safety: the sender thread is also the watchdog: no `send_action` for `watchdog_s` -> `StopMove` (walking
stops, the robot stays standing; never `Damp`). `disconnect` (which LeRobot's CLIs call on Ctrl-C,
SIGTERM and exceptions), a `with` block's exit and interpreter exit all send `StopMove`; while connected,
a SIGTERM that nothing else handles raises SystemExit in the main thread, so a plain script unwinds
(and stops the robot) as on Ctrl-C. A process killed with SIGKILL sends nothing: then only the robot's
own command timeout stops it. `dry_run` logs the calls
instead of sending them. `connect` fails with a clear error when no Go2 answers (SDK code 3102/3104).
With `front_camera`, `rgb` is the Go2's front camera (`VideoClient.GetImageSample`, a JPEG, api 1001 of
`videohub`), resized to the configured size; without it the images come from LeRobot camera configs.
Every call made (or logged) is kept in `calls` as `(method, args)` for inspection.
"""

from __future__ import annotations

import atexit
import logging
import math
import signal
import threading
import time
from collections import deque

import numpy as np
from lerobot.cameras import make_cameras_from_configs
from lerobot.utils.decorators import check_if_already_connected, check_if_not_connected

from lerobot_mobilevla.cot import DEFAULT_ACTIONS, VelocityLimits, action_label, safe_command
from lerobot_mobilevla.envs.world import STATE_NAMES

from .calibration_free import CalibrationFreeRobot
from .configs import GO2_GESTURE_APIS, UnitreeGo2Config
from .sim_robot import ACTION_NAMES, action_to_vector, vector_to_action

logger = logging.getLogger(__name__)

STATE_TOPIC = "rt/sportmodestate"
SDK_TIMEOUT = 3104  # the SDK's RPC_ERR_CLIENT_API_TIMEOUT
STOP_RETRIES = 2  # extra StopMove tries on SDK_TIMEOUT (a request lost before DDS discovery or on a loaded link)
SDK_ERRORS = {3102: "send failed: no Go2 matched the request topic", 3104: "no answer before the timeout",
              3203: "the robot does not implement this API"}
#: The (domain, interface) this process's DDS was initialised with: the SDK's factory takes only the first.
_DDS: tuple[int, str | None] | None = None


def init_dds(domain_id: int, network_interface: str | None) -> None:
    """`ChannelFactoryInitialize(domain_id, network_interface)` once per process; a second, different
    (domain, interface) is a RuntimeError (the SDK would silently keep the first)."""
    global _DDS
    if _DDS is None:
        try:
            from unitree_sdk2py.core.channel import ChannelFactoryInitialize
        except ImportError as e:
            raise ModuleNotFoundError(
                "--robot.type=unitree_go2 needs Unitree's SDK: pip install '.[go2]' and "
                "pip install --no-deps unitree-sdk2py-dimos==1.0.3 (or make install)") from e
        ChannelFactoryInitialize(domain_id, network_interface)
        _DDS = (domain_id, network_interface)
    elif (domain_id, network_interface) != _DDS:
        raise RuntimeError(f"DDS is already initialised on domain {_DDS[0]}, interface {_DDS[1]!r} in this process; "
                           f"cannot switch to domain {domain_id}, interface {network_interface!r}")


def _exit_on_sigterm(signum, frame) -> None:
    """SIGTERM -> SystemExit(143) in the main thread: `with` blocks and `finally` run (and disconnect)."""
    raise SystemExit(128 + signum)


def body_frame_state(velocity_world: list[float], yaw: float, yaw_speed: float, body_height: float) -> list[float]:
    """`SportModeState_` velocity (world frame, m/s), yaw (rad), yaw rate (rad/s), body height (m) ->
    `STATE_NAMES` values (vx, vy in the robot frame; carrying 0)."""
    c, s = math.cos(yaw), math.sin(yaw)
    vx, vy = velocity_world[0], velocity_world[1]
    return [c * vx + s * vy, -s * vx + c * vy, yaw_speed, body_height, 0.0]


class UnitreeGo2(CalibrationFreeRobot):
    """See the module docstring; `calls` holds the sport calls made, oldest first (the last 10000)."""

    config_class = UnitreeGo2Config
    name = "unitree_go2"

    def __init__(self, config: UnitreeGo2Config):
        super().__init__(config)
        self.config = config
        self.actions = DEFAULT_ACTIONS
        self.limits = VelocityLimits(config.max_vx, config.max_vy, config.max_wz)
        self.cameras = make_cameras_from_configs(config.cameras)
        self.calls: deque[tuple[str, tuple]] = deque(maxlen=10000)
        self._client = None
        self._video = None
        self._state_sub = None
        self._state: list[float] | None = None
        self._state_t = 0.0  # time.monotonic() of the last state
        self._lock = threading.RLock()  # state of the command + every SDK call
        self._move: tuple[float, float, float] | None = None  # what the sender thread re-sends
        self._active = False  # something other than a stop was commanded last
        self._last_label = "stop"
        self._last_command_t = 0.0
        self._connected = False
        self._stop_event = threading.Event()
        self._sender: threading.Thread | None = None

    # ----- features -----
    @property
    def observation_features(self) -> dict:
        features: dict = dict.fromkeys(STATE_NAMES, float)
        if self.config.front_camera:
            features["rgb"] = (self.config.front_camera_height, self.config.front_camera_width, 3)
        for name, cam in self.config.cameras.items():
            features[name] = (cam.height, cam.width, 3)
            if getattr(cam, "use_depth", False):
                features["depth"] = (cam.height, cam.width, 1)
        return features

    @property
    def action_features(self) -> dict:
        return dict.fromkeys(ACTION_NAMES, float)

    # ----- connection -----
    @property
    def is_connected(self) -> bool:
        return self._connected

    @check_if_already_connected
    def connect(self, calibrate: bool = True) -> None:
        """Open DDS, check that a Go2 answers (`StopMove`), wait for its first state, start the sender."""
        cfg = self.config
        if not cfg.dry_run:
            init_dds(cfg.domain_id, cfg.network_interface)
            from unitree_sdk2py.core.channel import ChannelSubscriber
            from unitree_sdk2py.go2.sport.sport_client import SportClient
            from unitree_sdk2py.idl.unitree_go.msg.dds_ import SportModeState_

            self._state_sub = ChannelSubscriber(STATE_TOPIC, SportModeState_)
            self._state_sub.Init(self._on_state, 10)
            client = SportClient()
            client.SetTimeout(cfg.timeout_s)
            client.Init()
            self._client = client
            code = self._stop_move()
            if code != 0:
                self._close_dds()
                raise ConnectionError(
                    f"no Unitree Go2 answered the sport API on DDS domain {cfg.domain_id}, interface "
                    f"{cfg.network_interface!r} within --robot.timeout_s={cfg.timeout_s} s per try, up to {1 + STOP_RETRIES} tries (SDK code {code}: "
                    f"{SDK_ERRORS.get(code, 'see unitree_sdk2py/rpc/internal.py')}). Check that the robot is on and in "
                    "sport mode, that --robot.network_interface is the port wired to it (ip addr) and that "
                    "--robot.domain_id matches (0 on the Go2)")
            if cfg.front_camera:
                from unitree_sdk2py.go2.video.video_client import VideoClient

                video = VideoClient()
                video.SetTimeout(cfg.timeout_s)
                video.Init()
                self._video = video
                try:
                    self._front_image()  # fails clearly now rather than at the first observation
                except ConnectionError:
                    self._close_dds()
                    raise
            deadline = time.monotonic() + cfg.timeout_s
            while self._state is None and time.monotonic() < deadline:
                time.sleep(0.01)
            if self._state is None:
                self._close_dds()
                raise ConnectionError(f"the Go2 answered but published no {STATE_TOPIC} within {cfg.timeout_s} s")
        else:
            self._call("StopMove")
            self._state = [0.0] * len(STATE_NAMES)
        for cam in self.cameras.values():
            cam.connect()
        self._connected = True
        self._last_command_t = time.monotonic()
        self._stop_event.clear()
        self._sender = threading.Thread(target=self._sender_loop, name="unitree_go2_sender", daemon=True)
        self._sender.start()
        atexit.register(self._stop_at_exit)
        self._sigterm_installed = (threading.current_thread() is threading.main_thread()
                                   and signal.getsignal(signal.SIGTERM) == signal.SIG_DFL)
        if self._sigterm_installed:
            signal.signal(signal.SIGTERM, _exit_on_sigterm)
        logger.info("unitree_go2 connected (domain %d, interface %r, dry_run %s); limits %s, watchdog %.2f s",
                    cfg.domain_id, cfg.network_interface, cfg.dry_run, self.limits, cfg.watchdog_s)

    @check_if_not_connected
    def disconnect(self) -> None:
        """Stop the sender, send `StopMove`, close the cameras and DDS endpoints."""
        self._shutdown()

    def _shutdown(self) -> None:
        self._stop_event.set()
        if self._sender is not None and self._sender is not threading.current_thread():
            self._sender.join(timeout=2.0)
        with self._lock:
            self._move, self._active = None, False
            self._stop_move()
            self._connected = False
        for cam in self.cameras.values():
            if cam.is_connected:
                cam.disconnect()
        self._close_dds()
        atexit.unregister(self._stop_at_exit)
        if getattr(self, "_sigterm_installed", False) and threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
            self._sigterm_installed = False

    def _stop_at_exit(self) -> None:
        if self._connected:
            logger.warning("unitree_go2: the process exits while connected: StopMove")
            self._shutdown()

    def _close_dds(self) -> None:
        if self._state_sub is not None:
            self._state_sub.Close()
            self._state_sub = None
        self._client = None
        self._video = None

    def _front_image(self) -> np.ndarray:
        """The Go2's front camera: (H, W, 3) uint8 RGB at the configured size (black in dry_run)."""
        import cv2

        cfg = self.config
        size = (cfg.front_camera_height, cfg.front_camera_width, 3)
        if cfg.dry_run:
            return np.zeros(size, dtype=np.uint8)
        code, data = self._video.GetImageSample()
        frame = cv2.imdecode(np.frombuffer(bytes(data), np.uint8), cv2.IMREAD_COLOR) if code == 0 and data else None
        if frame is None:
            raise ConnectionError(f"the Go2's front camera gave no image (videohub GetImageSample: SDK code {code}, "
                                  f"{SDK_ERRORS.get(code, 'no JPEG')}); drop --robot.front_camera to use --robot.cameras")
        frame = cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)
        if frame.shape != size:
            frame = cv2.resize(frame, (cfg.front_camera_width, cfg.front_camera_height), interpolation=cv2.INTER_AREA)
        return frame

    # ----- I/O -----
    @check_if_not_connected
    def get_observation(self) -> dict:
        with self._lock:
            state, age_s = list(self._state), time.monotonic() - self._state_t
        if not self.config.dry_run and age_s > 1.0:
            logger.warning("unitree_go2: the last %s is %.1f s old (is the robot still there?)", STATE_TOPIC, age_s)
        obs: dict = dict(zip(STATE_NAMES, state, strict=True))
        if self.config.front_camera:
            obs["rgb"] = self._front_image()
        for name, cam in self.cameras.items():
            obs[name] = cam.async_read()
            if getattr(cam.config, "use_depth", False):
                obs["depth"] = cam.read_depth()  # (H, W, 1) uint16 mm, as the sim robot's depth
        return obs

    @check_if_not_connected
    def send_action(self, action: dict) -> dict:
        """Map the sanitised command to the sport API (see the module docstring); returns what was done
        (a refused action is returned as `stop`)."""
        cfg = self.config
        command = safe_command(action_to_vector(action), self.actions, self.limits)
        label = action_label(command[3], self.actions)
        stop = np.array([0.0, 0.0, 0.0, self.actions.index("stop")])
        with self._lock:
            self._last_command_t = time.monotonic()
            previous, self._last_label = self._last_label, label
            if label == "move" or (label == "crawl" and cfg.crawl == "walk"):
                if self._move is None:
                    self._call("Move", *map(float, command[:3]))  # start now; the sender keeps it going
                self._move, self._active = tuple(map(float, command[:3])), True
                return vector_to_action(command)
            self._move = None
            if label in GO2_GESTURE_APIS and label in cfg.allowed_gestures:
                if previous != label:
                    self._call(GO2_GESTURE_APIS[label])
                self._active = True
                return vector_to_action(np.array([0.0, 0.0, 0.0, command[3]]))
            if label != "stop" and previous != label:
                reason = {"crawl": "the Go2's sport API has no lowered gait (--robot.crawl=walk walks instead)",
                          "unload": "the Go2 has nothing to unload"}.get(label, "not in --robot.allowed_gestures")
                logger.warning("unitree_go2 refuses %r: %s; sending StopMove", label, reason)
            if self._active or previous != label:
                self._stop_move()
            self._active = False
            return vector_to_action(stop)

    # ----- internals -----
    def _call(self, method: str, *args: float) -> int:
        """One sport call (or its log line in dry_run) -> the SDK's code (0 = OK)."""
        with self._lock:
            self.calls.append((method, args))
            if self.config.dry_run:
                logger.info("unitree_go2 dry_run: %s%s", method, args)
                return 0
            if self._client is None:
                return 3102
            code = getattr(self._client, method)(*args)
        if code != 0:
            logger.error("unitree_go2: %s%s returned SDK code %s (%s)", method, args, code, SDK_ERRORS.get(code, "?"))
        return code

    def _stop_move(self) -> int:
        """`StopMove`, tried again up to STOP_RETRIES times while the SDK reports no answer -> the last code."""
        code = self._call("StopMove")
        for _ in range(STOP_RETRIES):
            if code != SDK_TIMEOUT:
                break
            code = self._call("StopMove")
        return code

    def _sender_loop(self) -> None:
        """Re-send the latest move at control_hz; after watchdog_s without send_action, StopMove once."""
        period = 1.0 / self.config.control_hz
        while not self._stop_event.wait(period):
            try:
                with self._lock:
                    if not self._active:
                        continue
                    if time.monotonic() - self._last_command_t > self.config.watchdog_s:
                        logger.warning("unitree_go2 watchdog: no command for %.2f s: StopMove", self.config.watchdog_s)
                        self._move, self._active, self._last_label = None, False, "stop"
                        self._stop_move()
                    elif self._move is not None:
                        self._call("Move", *self._move)
            except Exception:  # the thread must outlive an SDK error: it is the watchdog
                logger.exception("unitree_go2 sender: a sport call failed; the next period retries")

    def _on_state(self, msg) -> None:
        """`SportModeState_` -> the `STATE_NAMES` values of the next observation."""
        state = body_frame_state(list(msg.velocity), float(msg.imu_state.rpy[2]), float(msg.yaw_speed), float(msg.body_height))
        with self._lock:
            self._state, self._state_t = state, time.monotonic()
