"""A stand-in LeKiwi host on 127.0.0.1 speaking LeRobot's LeKiwi ZMQ protocol (lekiwi_host.py): it binds the
command PULL socket and the observation PUSH socket, publishes an observation (JSON header with the state
keys + one JPEG per camera) every 20 ms and records every command it receives, as JSON dicts."""

from __future__ import annotations

import contextlib
import json
import threading
import time

import cv2
import numpy as np
import zmq

STATE_KEYS = ("arm_shoulder_pan.pos", "arm_shoulder_lift.pos", "arm_elbow_flex.pos", "arm_wrist_flex.pos",
              "arm_wrist_roll.pos", "arm_gripper.pos", "x.vel", "y.vel", "theta.vel")


class StandInLeKiwiHost:
    def __init__(self, cameras: dict[str, tuple[int, int]]):
        self.cameras = cameras  # name -> (height, width)
        self.received: list[dict] = []
        self._context = zmq.Context()
        self._cmd = self._context.socket(zmq.PULL)
        self.port_cmd = self._cmd.bind_to_random_port("tcp://127.0.0.1")
        self._obs = self._context.socket(zmq.PUSH)
        self._obs.setsockopt(zmq.SNDHWM, 2)
        self.port_observations = self._obs.bind_to_random_port("tcp://127.0.0.1")
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> StandInLeKiwiHost:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self._cmd.close(linger=0)
        self._obs.close(linger=0)
        self._context.term()

    def wait_for(self, count: int, timeout_s: float = 5.0) -> list[dict]:
        end = time.monotonic() + timeout_s
        while len(self.received) < count and time.monotonic() < end:
            time.sleep(0.01)
        return list(self.received)

    def _run(self) -> None:
        rng = np.random.default_rng(0)
        while not self._stop.is_set():
            try:
                while True:
                    self.received.append(json.loads(self._cmd.recv_string(zmq.NOBLOCK)))
            except zmq.Again:
                pass
            header = {"_cams": list(self.cameras), **dict.fromkeys(STATE_KEYS, 0.0)}
            frames = [cv2.imencode(".jpg", rng.integers(0, 255, (h, w, 3), dtype=np.uint8))[1].tobytes()
                      for h, w in self.cameras.values()]
            with contextlib.suppress(zmq.Again):
                self._obs.send_multipart([json.dumps(header).encode(), *frames], flags=zmq.NOBLOCK)
            time.sleep(0.02)
