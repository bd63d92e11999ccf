"""The legged Go2 backend against the kinematic body, in the same run: velocity tracking, env steps/s and
the scripted expert's success on the six QUARD tasks.

    MUJOCO_GL=egl OMP_NUM_THREADS=1 python benchmarks/bench_go2_backend.py [--episodes 3] [--seconds 4]

Tracking: in an empty arena, each command of `COMMANDS` (vx, vy m/s, wz rad/s) is held for `--seconds`
after 1 s standing; the error is measured every control step (10 Hz) over the second half of the hold
(steady state): linear |(vx, vy) - command| (m/s) and |wz - command| (rad/s), mean and p90 over all steps
of all commands (instantaneous: a trotting body's velocity oscillates within a gait cycle), and the same
errors of each command's window-mean velocity (the steady-state bias), mean and max over the commands. Steps/s: the tracking env steps (128x128 RGB-D + 256 points rendered every step).
Expert: `expert_rollout` over seeds 0..episodes-1 per task (32x32 images; the expert ignores them).
Prints one JSON object.
"""

from __future__ import annotations

import json
import os
import time

import numpy as np

from lerobot_mobilevla.cli import docstring_parser
from lerobot_mobilevla.cot import DEFAULT_ACTIONS
from lerobot_mobilevla.envs import (
    CameraSpec,
    Layout,
    MobileVLAEnv,
    MobileVLAWorld,
    WorldConfig,
    expert_rollout,
)
from lerobot_mobilevla.envs.quard import QUARD_TASKS

BACKENDS = ("kinematic", "go2")
COMMANDS = ((0.3, 0.0, 0.0), (0.6, 0.0, 0.0), (1.0, 0.0, 0.0), (-0.3, 0.0, 0.0), (0.0, 0.3, 0.0),
            (0.0, 0.0, 0.8), (0.5, 0.0, 0.5), (0.4, 0.2, -0.6))
MOVE, STOP = DEFAULT_ACTIONS.index("move"), DEFAULT_ACTIONS.index("stop")


def tracking(backend: str, seconds: float) -> dict:
    world = MobileVLAWorld(WorldConfig(camera=CameraSpec(width=128, height=128), backend=backend))
    fps = world.config.fps
    lin, yaw, bias_lin, bias_yaw, steps, busy = [], [], [], [], 0, 0.0
    for command in COMMANDS:
        world.load(Layout((-30, 30, -30, 30), [], (0.0, 0.0, 0.0)))
        t = time.perf_counter()
        for _ in range(fps):
            world.step([0.0, 0.0, 0.0, STOP])
        hold = int(seconds * fps)
        window = []
        for k in range(hold):
            state = world.step([*command, MOVE])["state"]
            if k >= hold // 2:
                window.append(state[:3])
                lin.append(float(np.hypot(state[0] - command[0], state[1] - command[1])))
                yaw.append(abs(float(state[2] - command[2])))
        mean = np.mean(window, axis=0)
        bias_lin.append(float(np.hypot(mean[0] - command[0], mean[1] - command[1])))
        bias_yaw.append(abs(float(mean[2] - command[2])))
        busy += time.perf_counter() - t
        steps += fps + hold
    world.close()
    return {"linear_error_mps": {"mean": round(float(np.mean(lin)), 3), "p90": round(float(np.percentile(lin, 90)), 3)},
            "yaw_rate_error_radps": {"mean": round(float(np.mean(yaw)), 3), "p90": round(float(np.percentile(yaw, 90)), 3)},
            "bias_linear_mps": {"mean": round(float(np.mean(bias_lin)), 3), "max": round(max(bias_lin), 3)},
            "bias_yaw_rate_radps": {"mean": round(float(np.mean(bias_yaw)), 3), "max": round(max(bias_yaw), 3)},
            "per_command_bias": [[round(a, 3), round(b, 3)] for a, b in zip(bias_lin, bias_yaw, strict=True)],
            "steps_per_s": round(steps / busy, 1), "steps": steps}


def expert_success(backend: str, episodes: int) -> dict:
    rates, t, steps = {}, time.perf_counter(), 0
    for task in QUARD_TASKS:
        env = MobileVLAEnv(task=task, image_size=32, num_points=64, backend=backend)
        oks = []
        for seed in range(episodes):
            records = list(expert_rollout(env, seed))
            steps += len(records)
            oks.append(bool(records[-1].info["is_success"]))
        env.close()
        rates[task] = f"{sum(oks)}/{len(oks)}"
    return {"success": rates, "steps_per_s": round(steps / (time.perf_counter() - t), 1)}


def main() -> None:
    parser = docstring_parser(__doc__)
    parser.add_argument("--episodes", type=int, default=3, help="expert episodes per task and backend (0: skip)")
    parser.add_argument("--seconds", type=float, default=4.0, help="hold time per tracking command (s)")
    args = parser.parse_args()
    out: dict = {"load_avg": round(os.getloadavg()[0], 2), "commands": [list(c) for c in COMMANDS]}
    for backend in BACKENDS:
        out[backend] = {"tracking": tracking(backend, args.seconds)}
    if args.episodes > 0:
        for backend in BACKENDS:
            out[backend]["expert"] = expert_success(backend, args.episodes)
    out["go2_over_kinematic_steps_per_s"] = round(out["go2"]["tracking"]["steps_per_s"] / out["kinematic"]["tracking"]["steps_per_s"], 3)
    out["load_avg_end"] = round(os.getloadavg()[0], 2)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
