"""SFT throughput and peak memory: `mobilevla_r1` (tiny) against LeRobot's ACT, same data, same run.

Both train through the real `lerobot-train` CLI on expert datasets of our MuJoCo world generated with
the same seeds (ACT gets the RGB-only copy: it takes 3-channel cameras only). Throughput is samples/s
over the timed steps (LeRobot's own `updt_s` + `data_s` per logged step, the first log interval is
dropped as warm-up); peak memory is the training process's peak RSS (psutil polling, 20 Hz).
Inference peak memory: a process that loads the checkpoint and runs `select_action` decisions.

    .venv/bin/python benchmarks/bench_sft.py [--steps 60] [--batch-size 8] [--episodes 1]
"""

from __future__ import annotations

import json
import os
import platform
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import psutil

from lerobot_mobilevla.cli import docstring_parser

BIN = Path(sys.executable).parent
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}


def run_with_peak_rss(cmd: list[str], log: Path) -> tuple[int, float, float]:
    """Run `cmd`, writing its output to `log`. -> (return code, wall s, peak RSS MiB of it and its children)."""
    start = time.perf_counter()
    peak = 0
    with log.open("w") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=ENV)
        ps = psutil.Process(proc.pid)
        while proc.poll() is None:
            try:
                rss = ps.memory_info().rss + sum(c.memory_info().rss for c in ps.children(recursive=True))
                peak = max(peak, rss)
            except psutil.Error:
                pass
            time.sleep(0.05)
    return proc.returncode, time.perf_counter() - start, peak / 2**20


def generate(root: Path, episodes: int, rgb_only: bool, image_size: int = 64) -> None:
    cmd = [sys.executable, "-m", "lerobot_mobilevla.envs.generate_dataset", "--task", "all", "--episodes", str(episodes),
           "--root", str(root), "--repo-id", f"local/{root.name}", "--seed", "0", "--image-size", str(image_size)]
    if rgb_only:
        cmd += ["--no-depth", "--no-points"]
    subprocess.run(cmd, check=True, env=ENV, capture_output=True)


def samples_per_s(log_text: str, batch_size: int) -> float:
    times = [float(u) + float(d) for u, d in re.findall(r"updt_s:([0-9.]+) data_s:([0-9.]+)", log_text)]
    timed = times[1:] or times
    return batch_size / (sum(timed) / len(timed))


def train(policy_args: list[str], dataset: Path, out: Path, steps: int, batch_size: int, log: Path) -> dict:
    cmd = [str(BIN / "lerobot-train"), *policy_args, "--policy.device=cpu", "--policy.push_to_hub=false",
           f"--dataset.repo_id=local/{dataset.name}", f"--dataset.root={dataset}", f"--output_dir={out}",
           f"--steps={steps}", f"--batch_size={batch_size}", "--log_freq=10", f"--save_freq={steps}",
           "--num_workers=0", "--wandb.enable=false"]
    code, wall, peak = run_with_peak_rss(cmd, log)
    if code != 0:
        raise SystemExit(f"training failed ({code}); see {log}")
    return {"samples_per_s": samples_per_s(log.read_text(), batch_size), "wall_s": wall, "peak_rss_mib": peak}


INFER = """
import sys, torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.factory import make_pre_post_processors
from lerobot_mobilevla.policy.modeling_mobilevla_r1 import MobileVLAR1Policy
ckpt, root = sys.argv[1], sys.argv[2]
policy = MobileVLAR1Policy.from_pretrained(ckpt)
pre, post = make_pre_post_processors(policy.config, pretrained_path=ckpt)
sample = LeRobotDataset("local/x", root=root)[0]
obs = {k: v for k, v in sample.items() if k.startswith("observation.")}
obs["task"] = sample["task"]
for _ in range(5):
    policy.reset(); post(policy.select_action(pre(obs)))
"""


def run_arguments(doc: str, steps: int, batch_size: int):
    """The SFT benchmarks' flags (`--steps`, `--batch-size`, `--episodes`) parsed, with these defaults."""
    parser = docstring_parser(doc)
    parser.add_argument("--steps", type=int, default=steps)
    parser.add_argument("--batch-size", type=int, default=batch_size)
    parser.add_argument("--episodes", type=int, default=1, help="expert episodes per task (7 tasks)")
    return parser.parse_args()


def main() -> None:
    args = run_arguments(__doc__, steps=60, batch_size=8)
    with tempfile.TemporaryDirectory(prefix="bench_sft_") as tmp:
        tmp = Path(tmp)
        generate(tmp / "sim_rgbd", args.episodes, rgb_only=False)
        generate(tmp / "sim_rgb", args.episodes, rgb_only=True)
        ours = train(["--policy.type=mobilevla_r1"], tmp / "sim_rgbd", tmp / "ours", args.steps, args.batch_size, tmp / "ours.log")
        act = train(["--policy.type=act", "--policy.pretrained_backbone_weights=null"], tmp / "sim_rgb", tmp / "act",
                    args.steps, args.batch_size, tmp / "act.log")
        ckpt = tmp / "ours" / "checkpoints" / "last" / "pretrained_model"
        code, _, infer_peak = run_with_peak_rss([sys.executable, "-c", INFER, str(ckpt), str(tmp / "sim_rgbd")], tmp / "infer.log")
        if code != 0:
            raise SystemExit((tmp / "infer.log").read_text()[-3000:])
    result = {
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, {psutil.virtual_memory().total / 2**30:.0f} GiB",
        "steps": args.steps, "batch_size": args.batch_size,
        "mobilevla_r1_tiny": ours, "act": act,
        "throughput_ratio_ours_over_act": ours["samples_per_s"] / act["samples_per_s"],
        "inference_peak_rss_mib": infer_peak,
    }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
