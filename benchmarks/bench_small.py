"""SFT throughput and peak memory of the `small` preset (SmolLM2-135M-Instruct + EfficientNet-Lite0 at 128 px, LoRA)
beside the `tiny` preset, in the same run on the same data.

Both train through the real `lerobot-train` CLI, one after the other, one torch thread each, on one expert dataset
of our MuJoCo world rendered at 128 px (the six QUARD tasks and VLN, `--episodes` each; the tiny preset resizes to
its 64 px); throughput and peak RSS as `bench_sft.py` measures them (LeRobot's `updt_s + data_s`, first log
interval dropped; the process tree's peak RSS). The 1-minute load average before and after each run is recorded:
on a shared machine the absolute rates move with it.

    .venv/bin/python benchmarks/bench_small.py [--steps 30] [--batch-size 4] [--episodes 1]
"""

from __future__ import annotations

import json
import os
import platform
import tempfile
from pathlib import Path

import psutil
from bench_sft import ENV, generate, run_arguments, train

PRESETS = {"tiny": ["--policy.type=mobilevla_r1"],
           "small": ["--policy.type=mobilevla_r1", "--policy.preset=small", "--policy.use_amp=false"]}


def main() -> None:
    args = run_arguments(__doc__, steps=30, batch_size=4)
    ENV["OMP_NUM_THREADS"] = "1"
    result = {"machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
                         f"{psutil.virtual_memory().total / 2**30:.0f} GiB",
              "steps": args.steps, "batch_size": args.batch_size, "image_size": 128}
    with tempfile.TemporaryDirectory(prefix="bench_small_") as tmp:
        tmp = Path(tmp)
        generate(tmp / "sim128", args.episodes, rgb_only=False, image_size=128)
        for name, policy_args in PRESETS.items():
            before = os.getloadavg()[0]
            run = train(policy_args, tmp / "sim128", tmp / name, args.steps, args.batch_size, tmp / f"{name}.log")
            result[name] = {**run, "load_average_1min": [before, os.getloadavg()[0]]}
            print(name, json.dumps(result[name]), flush=True)
    result["throughput_ratio_small_over_tiny"] = result["small"]["samples_per_s"] / result["tiny"]["samples_per_s"]
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
