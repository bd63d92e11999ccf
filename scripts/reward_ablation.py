#!/usr/bin/env python
"""The paper's reward ablation on our MuJoCo world: GRPO from one SFT checkpoint with each reward alone,
each pair and all three, then `eval.py` over the same held-out seeds, in the paper's ablation layout.

    python scripts/reward_ablation.py --run-dir outputs/tiny [--episodes 3] [--tasks go_to,crawl,vln]

Uses the run of `train.py` in `--run-dir` (its data, SFT checkpoint and the preset's "grpo" section);
each variant's GRPO output goes to `<run-dir>/ablation/<name>/`, the tables to `<run-dir>/ablation/eval/`.
"""

from __future__ import annotations

import argparse
import itertools
import json
import subprocess
import sys
from pathlib import Path

REWARDS = ("movement", "action", "format")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run-dir", type=Path, default=Path("outputs/tiny"))
    parser.add_argument("--config", type=Path, default=Path("policy_configs/tiny.json"))
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--tasks", default="go_to,crawl,vln")
    parser.add_argument("--episode-length", type=int, default=60)
    parser.add_argument("--grpo-steps", type=int, default=None, help="override the preset's GRPO max_steps for every variant")
    args = parser.parse_args()
    preset = json.loads(args.config.read_text())
    sft = args.run_dir / "sft" / preset["sft"]["phases"][-1]["name"] / "checkpoints" / "last" / "pretrained_model"
    data = args.run_dir / "data"
    repo_id = preset["data"].get("repo_id", f"local/{preset.get('name', 'mobilevla')}_sim")
    if not sft.is_dir():
        raise SystemExit(f"{sft}: no SFT checkpoint; run `python train.py --config {args.config}` first")
    policies = [f"--policy=sft={sft}"]
    for size in (1, 2, 3):
        for subset in itertools.combinations(REWARDS, size):
            name = f"grpo[{','.join(subset)}]" if size < 3 else "grpo"
            out = args.run_dir / "ablation" / "_".join(subset)
            if not (out / "pretrained_model").is_dir() or not (out / "grpo_summary.json").is_file():
                config = {**preset["grpo"], "rewards": list(subset), **({"max_steps": args.grpo_steps} if args.grpo_steps else {})}
                subprocess.run([sys.executable, "-m", "lerobot_mobilevla.rl.stage", f"--policy-path={sft}",
                                f"--dataset-root={data}", f"--repo-id={repo_id}", f"--output-dir={out}",
                                f"--config-json={json.dumps(config)}"], check=True)
            policies.append(f"--policy={name}={out / 'pretrained_model'}")
    subprocess.run([sys.executable, "eval.py", *policies, f"--out={args.run_dir / 'ablation' / 'eval'}",
                    f"--episodes={args.episodes}", f"--tasks={args.tasks}", f"--episode-length={args.episode_length}",
                    "--batch-size=1", "--videos=0", f"--train-dataset={data}",
                    *(f"--policy-override={k}={v}" for k, v in preset.get("eval", {}).get("policy_override", {}).items())],
                   check=True)


if __name__ == "__main__":
    main()
