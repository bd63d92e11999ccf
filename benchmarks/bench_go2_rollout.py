"""`lerobot-rollout` decision rate on the Go2 stand-in over DDS, against the same policy's in-process rate.

1. Direct: the RGB-only checkpoint of `tests/robots/test_go2_rollout_e2e.py` (`tests/rgb_checkpoint.py`, fitted to
   answer one move) calls `select_action` on random (3, 48, 64) frames in this process: `--decisions` of them.
2. Over DDS: `python -m lerobot_mobilevla.robots.unitree_go2_standin --legged` (the MuJoCo legged Go2 walking in
   real time, its egocentric JPEG served as the front camera) and LeRobot's `lerobot-rollout --strategy.type=base
   --robot.type=unitree_go2 --robot.front_camera=true` at `--fps` for `--seconds`, both subprocesses, once for
   each count of `--beside` busy processes (a pure-Python loop each) started beside them: the load of the test
   suite's other worker. Decisions/s and the gaps between decisions come from `--policy.reasoning_log`'s `time`.

Usage: ``MUJOCO_GL=egl OMP_NUM_THREADS=1 python benchmarks/bench_go2_rollout.py [--seconds 20 --fps 10
--decisions 50 --beside 0,1,2]``. Prints one JSON object.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from go2_rollout import FITTED, rollout_command, start_standin, wait_ready  # noqa: E402
from rgb_checkpoint import rgb_only_checkpoint  # noqa: E402

from lerobot_mobilevla.cli import docstring_parser  # noqa: E402

HEIGHT, WIDTH = 48, 64
DOMAIN = 230  # apart from the tests' domains (1..99, 100..229)


def direct(checkpoint: Path, decisions: int) -> float:
    """Decisions per second of `select_action` in this process (after one warm-up decision)."""
    from lerobot_mobilevla.policy.modeling_mobilevla_r1 import MobileVLAR1Policy

    policy = MobileVLAR1Policy.from_pretrained(checkpoint)
    policy.eval()
    batch = {"observation.images.rgb": torch.rand(1, 3, HEIGHT, WIDTH), "task": ["go to the red chair"]}
    with torch.inference_mode():
        policy.reset()
        policy.select_action(batch)
        start = time.perf_counter()
        for _ in range(decisions):
            policy.select_action(batch)
    return decisions / (time.perf_counter() - start)


def over_dds(checkpoint: Path, seconds: float, fps: int, beside: int, tmp: Path) -> dict:
    """One stand-in + lerobot-rollout run with `beside` busy processes: decisions/s and the gaps (s)."""
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1", "WANDB_MODE": "disabled"}
    env.pop("DISPLAY", None)
    reasoning = tmp / f"reasoning_{beside}.jsonl"
    busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(beside)]
    standin = start_standin(DOMAIN, env, tmp / f"standin_{beside}.err")
    try:
        wait_ready(standin, tmp / f"standin_{beside}.err")
        done = subprocess.run(rollout_command(checkpoint, reasoning, DOMAIN, tmp / "calib", WIDTH, HEIGHT, fps, seconds),
                              capture_output=True, text=True, env=env, stdin=subprocess.DEVNULL, timeout=600)
        if done.returncode != 0:
            raise RuntimeError(done.stderr[-3000:])
    finally:
        standin.terminate()
        standin.communicate(timeout=30)
        for proc in busy:
            proc.terminate()
            proc.wait(timeout=30)
    times = [json.loads(line)["time"] for line in reasoning.read_text().splitlines()]
    gaps = np.diff(times)
    return {"beside": beside, "decisions": len(times), "decisions_per_s": round((len(times) - 1) / (times[-1] - times[0]), 2),
            "gap_median_s": round(float(np.median(gaps)), 3), "gap_p90_s": round(float(np.percentile(gaps, 90)), 3),
            "gap_max_s": round(float(gaps.max()), 3)}


def main() -> None:
    parser = docstring_parser(__doc__)
    parser.add_argument("--seconds", type=float, default=20.0, help="each rollout's --duration (s)")
    parser.add_argument("--fps", type=int, default=10)
    parser.add_argument("--decisions", type=int, default=50, help="direct select_action calls")
    parser.add_argument("--beside", default="0,1,2", help="comma-separated counts of busy processes beside a rollout")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        checkpoint = rgb_only_checkpoint(tmp / "rgb_only", height=HEIGHT, width=WIDTH, fit=FITTED)
        rate = direct(checkpoint, args.decisions)
        torch.set_num_threads(threads)
        runs = [over_dds(checkpoint, args.seconds, args.fps, int(k), tmp) for k in args.beside.split(",")]
    print(json.dumps({"direct_decisions_per_s": round(rate, 2), "fps": args.fps, "seconds": args.seconds, "rollouts": runs,
                      "machine": f"{platform.machine()} {os.cpu_count()} cpus, OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}"}))


if __name__ == "__main__":
    main()
