"""A stand-in Unitree Go2 for testing `--robot.type=unitree_go2` without the robot.

It serves the sport API with the SDK's own `Server("sport")` (every api id of the SDK's Go2 sport client
answers 0) and publishes `rt/sportmodestate` at `state_hz` (world-frame `velocity`, `position`,
`imu_state.rpy`, `yaw_speed`, `body_height`) of a body that walks at the last `Move` velocity until a
`StopMove` (or any other call) stops it: a kinematic point, or with `legged` the MuJoCo legged Go2 of
`envs/go2_legged.py` under its locomotion policy in real time (the sim-to-real check of the same code
path: the state is what the simulated legs achieve; its egocentric camera is also served as the Go2's front
camera, `videohub` api 1001 `GetImageSample`, a JPEG of `image_size` pixels at 10 Hz). It keeps walking when `Move` stops arriving, like a
robot with no timeout of its own, so a test shows that the client stops it. Every request is recorded as `{"t": time.time(), "api_id",
"method", "parameter", "pose"}` (pose: the body's `[x, y, yaw]` when it arrived) (in `calls`, and as JSON lines in `log_path` when given).

    python -m lerobot_mobilevla.robots.unitree_go2_standin --domain 1 --interface lo --log calls.jsonl [--legged]

Use a DDS domain other than 0 (the real robot's) on `lo`.
"""

from __future__ import annotations

import json
import math
import threading
import time
from pathlib import Path

from lerobot_mobilevla.cli import docstring_parser

STANDING_BODY_HEIGHT_M = 0.32


class StandInGo2:
    """The sport server and state publisher of one process; `start()` then `stop()`."""

    def __init__(self, domain_id: int, network_interface: str | None = "lo", state_hz: float = 50.0,
                 log_path: str | Path | None = None, legged: bool = False, image_size: int = 64):
        if domain_id == 0:
            raise ValueError("the stand-in Go2 refuses DDS domain 0 (the real robot's); use 1..232")
        self.domain_id, self.network_interface, self.state_hz = domain_id, network_interface, state_hz
        self.log_path = Path(log_path) if log_path else None
        self.legged, self.image_size = legged, image_size
        self._jpeg: bytes | None = None  # the latest front-camera frame (legged)
        self.calls: list[dict] = []
        self.velocity = (0.0, 0.0, 0.0)  # commanded vx, vy (robot frame, m/s), wz (rad/s)
        self.pose = [0.0, 0.0, 0.0]  # x, y (m), yaw (rad), world frame
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._published = threading.Event()
        self._thread: threading.Thread | None = None
        self._answer_delays: list[float] = []  # a slow link: the next requests answered this late (s), in turn

    def delay_answers(self, *seconds: float) -> None:
        """Answer the next `len(seconds)` sport requests that many seconds late each (a slow or lossy link)."""
        with self._lock:
            self._answer_delays.extend(float(s) for s in seconds)

    def start(self) -> StandInGo2:
        from unitree_sdk2py.core.channel import ChannelPublisher
        from unitree_sdk2py.go2.sport import sport_api
        from unitree_sdk2py.rpc.server import Server

        from .unitree_go2 import STATE_TOPIC, init_dds

        init_dds(self.domain_id, self.network_interface)
        api_names = {v: k.removeprefix("SPORT_API_ID_") for k, v in vars(sport_api).items() if k.startswith("SPORT_API_ID_")}
        server = Server(sport_api.SPORT_SERVICE_NAME)
        server._SetApiVersion(sport_api.SPORT_API_VERSION)
        for api_id, name in api_names.items():
            server._RegistHandler(api_id, self._handler(api_id, name), False)
        server.Start()
        self._server = server
        if self.legged:
            from unitree_sdk2py.go2.video import video_api

            video = Server(video_api.VIDEO_SERVICE_NAME)
            video._SetApiVersion(video_api.VIDEO_API_VERSION)
            video._Server__apiBinarySet = set()  # the SDK's Server starts it as a dict, so binary handlers fail
            video._RegistBinaryHandler(video_api.VIDEO_API_ID_GETIMAGESAMPLE, self._image_sample, False)
            video.Start()
            self._video_server = video
        from unitree_sdk2py.idl.unitree_go.msg.dds_ import SportModeState_

        self._publisher = ChannelPublisher(STATE_TOPIC, SportModeState_)
        self._publisher.Init()
        loop = self._legged_loop if self.legged else self._publish_loop
        self._thread = threading.Thread(target=loop, name="standin_go2_state", daemon=True)
        self._thread.start()
        if not self._published.wait(timeout=60.0):
            raise RuntimeError("the stand-in Go2 published no state within 60 s")
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)

    def calls_since(self, t: float) -> list[dict]:
        with self._lock:
            return [c for c in self.calls if c["t"] >= t]

    def _handler(self, api_id: int, name: str):
        def handle(parameter: str) -> tuple[int, str]:
            with self._lock:
                record = {"t": time.time(), "api_id": api_id, "method": name, "parameter": json.loads(parameter or "{}"),
                          "pose": list(self.pose)}
                self.calls.append(record)
                p = record["parameter"]
                self.velocity = (float(p["x"]), float(p["y"]), float(p["z"])) if name == "MOVE" else (0.0, 0.0, 0.0)
                if self.log_path is not None:
                    with self.log_path.open("a") as f:
                        f.write(json.dumps(record) + "\n")
                delay = self._answer_delays.pop(0) if self._answer_delays else 0.0
            time.sleep(delay)
            return 0, ""
        return handle

    def _image_sample(self, _parameter: list) -> tuple[int, list]:
        """`GetImageSample`: (0, the latest JPEG's bytes), or (1, nothing) before the first frame."""
        with self._lock:
            jpeg = self._jpeg
        return (0, list(jpeg)) if jpeg is not None else (1, [])

    def _publish(self, world_v: tuple[float, float], wz: float, body_height: float) -> None:
        from unitree_sdk2py.idl.default import unitree_go_msg_dds__SportModeState_

        msg = unitree_go_msg_dds__SportModeState_()
        msg.position = [self.pose[0], self.pose[1], 0.0]
        msg.velocity = [world_v[0], world_v[1], 0.0]
        msg.yaw_speed = wz
        msg.imu_state.rpy = [0.0, 0.0, self.pose[2]]
        msg.body_height = body_height
        self._publisher.Write(msg, 0.5)
        self._published.set()

    def _publish_loop(self) -> None:
        """The kinematic point: integrate the commanded velocity at state_hz."""
        dt = 1.0 / self.state_hz
        while not self._stop.wait(dt):
            with self._lock:
                vx, vy, wz = self.velocity
                x, y, yaw = self.pose
                c, s = math.cos(yaw), math.sin(yaw)
                world_v = (c * vx - s * vy, s * vx + c * vy)
                self.pose = [x + world_v[0] * dt, y + world_v[1] * dt, yaw + wz * dt]
            self._publish(world_v, wz, STANDING_BODY_HEIGHT_M)

    def _legged_loop(self) -> None:
        """The MuJoCo legged Go2 on an empty floor, one policy tick per 0.02 s of wall time; state each tick."""
        import cv2
        import mujoco

        from lerobot_mobilevla.envs.body import BodyConfig
        from lerobot_mobilevla.envs.camera import CameraSpec, RGBDRenderer
        from lerobot_mobilevla.envs.go2_legged import PHYSICS_DT, POLICY_DT, LeggedGo2
        from lerobot_mobilevla.envs.scene import Layout, build_model

        model = build_model(Layout((-50, 50, -50, 50)), BodyConfig(), 90.0, PHYSICS_DT, backend="go2")
        data = mujoco.MjData(model)
        legs = LeggedGo2(model)
        legs.reset(data, 0.0, 0.0, 0.0)
        renderer = RGBDRenderer(CameraSpec(width=self.image_size, height=self.image_size, fovy_deg=90.0))
        next_t, tick = time.monotonic(), 0
        while not self._stop.is_set():
            if tick % 5 == 0:  # the front camera at 10 Hz
                rgb, _ = renderer.render(model, data, "ego")
                ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
                with self._lock:
                    self._jpeg = jpeg.tobytes() if ok else None
            tick += 1
            with self._lock:
                command = self.velocity
            legs.tick(data, command)
            mujoco.mj_forward(model, data)
            v = data.qvel[legs.base_dof : legs.base_dof + 3]
            with self._lock:
                self.pose = [float(p) for p in legs.pose(data)]
            self._publish((float(v[0]), float(v[1])), float(legs.velocity(data)[2]),
                          STANDING_BODY_HEIGHT_M + legs.trunk_z_offset(data))
            # behind schedule (a loaded machine), drop the missed ticks rather than run back to back: the loop
            # would hold the GIL and starve the sport server's threads of it (requests then time out)
            next_t = max(next_t + POLICY_DT, time.monotonic())
            self._stop.wait(max(0.001, next_t - time.monotonic()))


def main(argv: list[str] | None = None) -> None:
    parser = docstring_parser(__doc__)
    parser.add_argument("--domain", type=int, default=1, help="DDS domain (not 0, the real robot's)")
    parser.add_argument("--interface", default="lo", help="network interface (default lo)")
    parser.add_argument("--state-hz", type=float, default=50.0, help="rt/sportmodestate rate (Hz)")
    parser.add_argument("--log", default=None, help="append every received request to this JSON-lines file")
    parser.add_argument("--legged", action="store_true", help="walk the MuJoCo legged Go2 (needs the go2 extra)")
    args = parser.parse_args(argv)
    standin = StandInGo2(args.domain, args.interface, args.state_hz, args.log, args.legged).start()
    print(f"stand-in Go2 ready on DDS domain {args.domain}, interface {args.interface!r}", flush=True)
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        standin.stop()


if __name__ == "__main__":
    main()
