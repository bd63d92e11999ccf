"""Env throughput: MobileVLA env steps/s (RGB + depth + points) vs raw MuJoCo step+render of the same scene,
and vector-env scaling 1 -> 2 workers as lerobot-eval builds them (`--eval.batch_size`).

    MUJOCO_GL=egl OMP_NUM_THREADS=1 python benchmarks/bench_env.py [--steps 300] [--image-size 128] [--task go_to] [--rounds 5]

Raw baselines in the same run and scene: (a) `mujoco.Renderer`, one render for RGB and one for depth;
(b) one `mjr_render` with RGB and depth read together (what the env does). Both do the same physics
substeps per frame as the env. Prints one JSON object.
"""

from __future__ import annotations

import json
import os
import platform
import time

import mujoco
import numpy as np

from lerobot_mobilevla.cli import docstring_parser
from lerobot_mobilevla.envs import MobileVLAEnv
from lerobot_mobilevla.envs.camera import RGBDRenderer


def drive(model, data) -> None:
    """Same motion as `env_rate`'s action [0.3, 0, 0.2, move], so the raw loops see the same views."""
    yaw = data.qpos[model.joint("yaw").qposadr[0]]
    data.ctrl[model.actuator("ax").id] = 0.3 * np.cos(yaw)
    data.ctrl[model.actuator("ay").id] = 0.3 * np.sin(yaw)
    data.ctrl[model.actuator("awz").id] = 0.2


def fresh_data(env: MobileVLAEnv):
    """MjData at the episode's start pose (as the env's reset leaves it)."""
    data = mujoco.MjData(env.world.model)
    data.qpos[:] = env.world.start_qpos
    mujoco.mj_forward(env.world.model, data)
    return data


def raw_renderer_rate(model, data, substeps: int, size: int, steps: int) -> float:
    r = mujoco.Renderer(model, size, size)
    r.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
    r.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
    t = time.perf_counter()
    for _ in range(steps):
        drive(model, data)
        mujoco.mj_step(model, data, nstep=substeps)
        r.update_scene(data, "ego")
        r.render()
        r.enable_depth_rendering()
        r.render()
        r.disable_depth_rendering()
    rate = steps / (time.perf_counter() - t)
    r.close()
    return rate


def raw_single_pass_rate(model, data, substeps: int, env: MobileVLAEnv, steps: int) -> float:
    r = RGBDRenderer(env.config.camera)
    r.render(model, data, "ego")
    t = time.perf_counter()
    for _ in range(steps):
        drive(model, data)
        mujoco.mj_step(model, data, nstep=substeps)
        r.render(model, data, "ego")
    rate = steps / (time.perf_counter() - t)
    r.close()
    return rate


def env_rate(env: MobileVLAEnv, steps: int) -> float:
    env.reset(seed=0)
    action = np.array([0.3, 0.0, 0.2, 0.0], dtype=np.float32)  # see drive()
    t = time.perf_counter()
    for _ in range(steps):
        _, _, term, trunc, _ = env.step(action)
        if term or trunc:
            env.reset(seed=0)
    return steps / (time.perf_counter() - t)


def vector_rate(task: str, size: int, n_envs: int, steps: int) -> float:
    from lerobot.envs.factory import make_env, make_env_config

    cfg = make_env_config("mobilevla_quard", task=task, image_size=size)
    vec = make_env(cfg, n_envs=n_envs, use_async_envs=n_envs > 1)["mobilevla_quard"][0]
    vec.reset(seed=list(range(n_envs)))
    action = np.tile(np.array([0.3, 0.0, 0.2, 0.0], dtype=np.float32), (n_envs, 1))
    for _ in range(5):
        vec.step(action)
    t = time.perf_counter()
    for _ in range(steps):
        vec.step(action)
    rate = steps * n_envs / (time.perf_counter() - t)
    vec.close()
    return rate


def main() -> None:
    p = docstring_parser(__doc__)
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--image-size", type=int, default=128)
    p.add_argument("--task", default="go_to")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--skip-vector", action="store_true")
    args = p.parse_args()
    env = MobileVLAEnv(task=args.task, image_size=args.image_size)
    env.reset(seed=0)
    model, substeps = env.world.model, env.config.substeps
    raw_renderer_rate(model, fresh_data(env), substeps, args.image_size, 20)  # warm up
    # the machine is shared: interleave short rounds of the three loops and report medians
    per_round = max(20, args.steps // args.rounds)
    rounds = [
        (raw_renderer_rate(model, fresh_data(env), substeps, args.image_size, per_round),
         raw_single_pass_rate(model, fresh_data(env), substeps, env, per_round),
         env_rate(env, per_round))
        for _ in range(args.rounds)
    ]
    raw_a, raw_b, rate = (float(np.median([r[k] for r in rounds])) for k in range(3))
    ratio_b = float(np.median([r[2] / r[1] for r in rounds]))
    ratio_a = float(np.median([r[2] / r[0] for r in rounds]))
    env.close()
    out = {
        "machine": f"{platform.machine()} {os.cpu_count()} cpus",
        "load_average_1min": round(os.getloadavg()[0], 2),  # other processes share the CPUs
        "image_size": args.image_size, "task": args.task,
        "steps": args.steps, "physics_substeps_per_step": substeps,
        "raw_mujoco_renderer_rgb_plus_depth_per_s": round(raw_a, 1),
        "raw_single_pass_rgbd_per_s": round(raw_b, 1),
        "env_steps_per_s": round(rate, 1),
        "env_vs_raw_single_pass": round(ratio_b, 3),
        "env_vs_raw_mujoco_renderer": round(ratio_a, 3),
        "rounds": args.rounds,
    }
    if not args.skip_vector:
        one = vector_rate(args.task, args.image_size, 1, args.steps // 2)
        two = vector_rate(args.task, args.image_size, 2, args.steps // 2)
        out.update({"vector_1_worker_steps_per_s": round(one, 1), "vector_2_workers_steps_per_s": round(two, 1),
                    "vector_scaling_1_to_2": round(two / one, 2)})
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
