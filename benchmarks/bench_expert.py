"""Scripted-expert success per task over seeded episodes, and dataset generation frames/s.

    MUJOCO_GL=egl OMP_NUM_THREADS=1 python benchmarks/bench_expert.py [--episodes 100] [--tasks all]
        [--image-size 32] [--gen-episodes 2] [--gen-image-size 128]

Success uses the envs' own `info["is_success"]` (the adapted QUARD criteria, VLN-CE SR for vln) over seeds
0..episodes-1; the expert does not look at images, so a small `--image-size` only makes it faster.
Generation runs `generate_dataset.generate` into a temporary folder (video encoding and CoT rows included).
Prints one JSON object.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from pathlib import Path

from lerobot_mobilevla import metrics
from lerobot_mobilevla.cli import docstring_parser
from lerobot_mobilevla.envs import MobileVLAEnv, expert_rollout
from lerobot_mobilevla.envs.generate_dataset import generate, parse_tasks


def expert_success(tasks: list[str], episodes: int, image_size: int) -> dict:
    per_task, vln_rows, steps, t = {}, [], 0, time.perf_counter()
    for task in tasks:
        env = MobileVLAEnv(suite="vln" if task == "vln" else "quard", task=task,
                           image_size=image_size)
        oks = []
        for seed in range(episodes):
            records = list(expert_rollout(env, seed))
            steps += len(records)
            oks.append(bool(records[-1].info["is_success"]))
            if task == "vln":
                vln_rows.append(records[-1].info["vln_metrics"])
        per_task[task] = oks
        env.close()
    out = {"episodes_per_task": episodes, "success_rate": {t: sum(v) / len(v) for t, v in per_task.items()},
           "failed_seeds": {t: [s for s, ok in enumerate(v) if not ok] for t, v in per_task.items()},
           "steps": steps, "steps_per_s": round(steps / (time.perf_counter() - t), 1)}
    quard = [(t, ok) for t, v in per_task.items() if t != "vln" for ok in v]
    if quard:
        out["quard_table"] = metrics.quard_success_table(quard)
    if vln_rows:
        out["vln"] = metrics.aggregate_vln(vln_rows)
    return out


def generation_rate(tasks: list[str], episodes: int, image_size: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        out = generate(tasks, episodes, Path(tmp) / "ds", "local/bench", seed=0, image_size=image_size, progress=False)
        dt = time.perf_counter() - t
    return {"episodes": out["episodes"], "frames": out["frames"], "seconds": round(dt, 1),
            "frames_per_s": round(out["frames"] / dt, 1), "image_size": image_size}


def main() -> None:
    p = docstring_parser(__doc__)
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--tasks", default="all")
    p.add_argument("--image-size", type=int, default=32)
    p.add_argument("--gen-episodes", type=int, default=2, help="episodes per task for the generation rate (0: skip)")
    p.add_argument("--gen-image-size", type=int, default=128)
    args = p.parse_args()
    tasks = parse_tasks(args.tasks)
    out = {"cpus": os.cpu_count(), "load_average_1min": round(os.getloadavg()[0], 2),
           "expert": expert_success(tasks, args.episodes, args.image_size)}
    if args.gen_episodes:
        out["generation"] = generation_rate(tasks, args.gen_episodes, args.gen_image_size)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
