#!/usr/bin/env python
"""The paper's reward ablation on our MuJoCo world: GRPO from one SFT checkpoint with each reward alone,
each pair and all three, then `eval.py` over the same held-out seeds, in the paper's ablation layout.

    python scripts/reward_ablation.py --config policy_configs/tiny_results.json [--episodes 10] [--tasks all]

Uses the run of `train.py --config <preset>` in `--run-dir` (default `outputs/<preset name>`): its data,
SFT checkpoint and the preset's "grpo" section. Each variant's GRPO output goes to
`<run-dir>/ablation/<rewards>/`, the tables to `<run-dir>/ablation/eval/`. The all-three variant is the
run's own GRPO checkpoint (`<run-dir>/grpo/`) unless `--grpo-steps` changes the budget, and evaluation
runs that the run's `eval/` already holds for the same checkpoint and seeds are reused, not repeated.
Interrupted: run it again; finished variants and evaluation runs are skipped.
"""

from __future__ import annotations

import itertools
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
import train  # noqa: E402  (the run layout and the GRPO stage call live in train.py)
from lerobot_mobilevla.cli import docstring_parser  # noqa: E402
from lerobot_mobilevla.evaluation import REWARDS  # noqa: E402


def variant_name(subset: tuple[str, ...]) -> str:
    """The policy name `eval.py` reads the reward set from: grpo[movement,action], or grpo for all three."""
    return "grpo" if len(subset) == len(REWARDS) else f"grpo[{','.join(subset)}]"


def reuse_main_runs(run_dir: Path, out: Path, names: list[str]) -> None:
    """Copy the run's own evaluation runs of `names` into the ablation's eval folder; eval.py keeps a copied
    run only when its recorded settings (checkpoint, weights, seeds, overrides) equal the ones asked for."""
    for name in names:
        source = run_dir / "eval" / "runs" / name
        target = out / "runs" / name
        if source.is_dir() and not target.exists():
            shutil.copytree(source, target)


def main() -> None:
    parser = docstring_parser(__doc__)
    parser.add_argument("--config", type=Path, default=Path("policy_configs/tiny.json"), help="the preset train.py ran")
    parser.add_argument("--run-dir", type=Path, default=None, help="train.py's --output-dir (default: outputs/<preset name>)")
    parser.add_argument("--episodes", type=int, default=None, help="episodes per QUARD task (default: the preset's eval episodes)")
    parser.add_argument("--vln-episodes", type=int, default=None, help="VLN episodes (default: --episodes; 0 skips VLN)")
    parser.add_argument("--tasks", default="all", help="eval.py's --tasks")
    parser.add_argument("--batch-size", type=int, default=None, help="parallel envs per lerobot-eval run (default: --episodes)")
    parser.add_argument("--episode-length", type=int, default=None, help="cap on steps per episode (default: each task's time limit)")
    parser.add_argument("--train-only", action="store_true", help="train the variants, evaluate later (a second call)")
    parser.add_argument("--grpo-steps", type=int, default=None, help="override the preset's GRPO max_steps for every variant")
    args = parser.parse_args()
    preset = train.load_preset(args.config)
    run_dir = args.run_dir or Path("outputs") / preset.get("name", args.config.stem)
    sft = train.sft_checkpoint_dir(preset, run_dir)
    data, repo_id = train.data_location(preset, run_dir)
    if not sft.is_dir():
        raise SystemExit(f"{sft}: no SFT checkpoint; run `python train.py --config {args.config}` first")
    settings = preset.get("eval", {})
    episodes = args.episodes or int(settings.get("episodes", 3))
    vln_episodes = episodes if args.vln_episodes is None else args.vln_episodes

    policies = {"sft": sft}
    for size in (1, 2, 3):
        for subset in itertools.combinations(REWARDS, size):
            name = variant_name(subset)
            if size == len(REWARDS) and args.grpo_steps is None and train.finished(run_dir / "grpo" / "stage"):
                policies[name] = run_dir / "grpo" / "pretrained_model"  # the run's own GRPO stage
                continue
            grpo = preset["grpo"]  # the stage's config (offline mode): the variant's rewards, its step budget
            config = {**grpo, "offline": {**grpo.get("offline", {}), "rewards": list(subset)},
                      "grpo": {**grpo.get("grpo", {}), **({"max_steps": args.grpo_steps} if args.grpo_steps else {})}}
            variant = "_".join(subset)
            policies[name] = train.run_grpo(config, sft, data, repo_id, run_dir / "ablation" / variant,
                                            run_dir / "logs" / f"ablation_{variant}.log")

    if args.train_only:
        return
    out = run_dir / "ablation" / "eval"
    reuse_main_runs(run_dir, out, ["sft", "grpo"])
    subprocess.run([sys.executable, str(ROOT / "eval.py"), *(f"--policy={n}={p}" for n, p in policies.items()), f"--out={out}",
                    f"--episodes={episodes}", f"--vln-episodes={vln_episodes}", f"--tasks={args.tasks}",
                    f"--batch-size={args.batch_size or episodes}", "--videos=0", f"--train-dataset={data}", "--no-expert",
                    *([f"--episode-length={args.episode_length}"] if args.episode_length else []),
                    *(f"--policy-override={k}={v}" for k, v in settings.get("policy_override", {}).items())],
                   check=True)


if __name__ == "__main__":
    main()
