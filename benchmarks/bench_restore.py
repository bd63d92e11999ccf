"""Restoring an online-GRPO start: the env's snapshot against replaying the expert's commands from reset.

    MUJOCO_GL=egl OMP_NUM_THREADS=1 python benchmarks/bench_restore.py [--starts 12] [--tasks all] [--image-size 64]

For each task and seed 0..starts-1 the expert runs once; the start is its step at 3/4 of the episode (late
starts are where stopping is decided, and the costliest to replay). Both ways are timed in the online
loop's order (each start restored after another task's start, so the scene is rebuilt every time), and
both are checked to give the observation the expert saw there. Prints one JSON object.
"""

from __future__ import annotations

import json
import time

import numpy as np

from lerobot_mobilevla.cli import docstring_parser
from lerobot_mobilevla.envs import QUARD_TASKS, MobileVLAEnv, expert_rollout


def expert_start(env: MobileVLAEnv, seed: int) -> tuple[list[np.ndarray], object, dict]:
    """-> (the commands to step k, the snapshot at k, the observation at k), k = 3/4 of the episode."""
    records = list(expert_rollout(env, seed, with_snapshots=True))
    k = (3 * len(records)) // 4
    return [r.action for r in records[:k]], records[k].snapshot, records[k].observation


def main() -> None:
    p = docstring_parser(__doc__)
    p.add_argument("--starts", type=int, default=12, help="starts per task")
    p.add_argument("--tasks", default="all", help="comma-separated QUARD tasks or 'all'")
    p.add_argument("--image-size", type=int, default=64)
    args = p.parse_args()
    tasks = list(QUARD_TASKS) if args.tasks == "all" else args.tasks.split(",")
    envs = {t: MobileVLAEnv(task=t, image_size=args.image_size) for t in tasks}
    starts = [(t, *expert_start(envs[t], seed)) for seed in range(args.starts) for t in tasks]
    replay_s = snapshot_s = 0.0
    for task, commands, snapshot, expected in starts:
        env = envs[task]
        env.reset(seed=snapshot.seed + 1000)  # another scene is loaded before each restore, as online
        t0 = time.perf_counter()
        restored = env.restore(snapshot)
        t1 = time.perf_counter()
        obs, _ = env.reset(seed=snapshot.seed)
        for command in commands:
            obs, *_ = env.step(command)
        t2 = time.perf_counter()
        snapshot_s, replay_s = snapshot_s + t1 - t0, replay_s + t2 - t1
        for key in ("depth", "agent_pos"):
            np.testing.assert_array_equal(obs[key], expected[key])
            np.testing.assert_array_equal(restored[key], expected[key])
    n = len(starts)
    print(json.dumps({"starts": n, "mean_replayed_steps": float(np.mean([len(s[1]) for s in starts])),
                      "replay_ms_per_restore": round(1000 * replay_s / n, 2),
                      "snapshot_ms_per_restore": round(1000 * snapshot_s / n, 2),
                      "speedup": round(replay_s / snapshot_s, 1)}, indent=1))
    for env in envs.values():
        env.close()


if __name__ == "__main__":
    main()
