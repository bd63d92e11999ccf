#!/usr/bin/env python
"""Evaluate checkpoints in our MuJoCo world with the real `lerobot-eval` and write the paper's tables.

    python eval.py --policy sft=outputs/tiny/sft/step/checkpoints/last/pretrained_model \\
        --policy grpo=outputs/tiny/grpo/pretrained_model [--policy act=<ckpt>] --out outputs/eval \\
        [--episodes 25] [--tasks all] [--vln-episodes N] [--seed-offset 10000] [--batch-size 1] [--videos 2]
    python eval.py --policy "grpo[movement]"=<ckpt> --policy "grpo[movement,format]"=<ckpt> ...  # reward ablation

One `lerobot-eval` run per (checkpoint, task): `--env.type=mobilevla_quard --env.task=<task>` for the six
QUARD tasks and `--env.type=mobilevla_vln` for VLN, each under `<out>/runs/<policy>/<task>/` (LeRobot's
eval_info.json and videos, the env's episodes.jsonl, the log). A finished run whose settings are unchanged
is skipped, so an interrupted evaluation resumes. The env's image size, point count and depth / points
switches are read from each checkpoint's `config.json` input features, so RGB-only baselines such as ACT get
`--env.use_depth=false --env.use_points=false` automatically.

Held-out seeds: episode k of every task uses seed `--seed-offset + k` (default 10000..). The expert dataset
(`lerobot_mobilevla.envs.generate_dataset`) uses seeds `--seed + k` for k < episodes per task (default
0..episodes-1), so the two never meet while a dataset has fewer than 10000 episodes per task;
`--train-dataset` checks it against the dataset's own record. The scripted expert runs on the same seeds
as a reference row (`--no-expert` to skip).

Outputs in `<out>/`: results.md, results.csv, quard_success.png, vln_metrics.png
(`lerobot_mobilevla.evaluation`), and the first `--videos` videos of each run.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm

from lerobot_mobilevla import evaluation
from lerobot_mobilevla.cli import docstring_parser
from lerobot_mobilevla.envs.generate_dataset import (
    ALL_TASKS,
    GENERATOR_META,
    parse_tasks,
)

BIN = Path(sys.executable).parent
EXPERT_IMAGE_SIZE = 32  # the expert reads the simulator's state, not the pixels


@dataclass
class EnvFlags:
    """What a checkpoint's inputs ask of the env (pixels, points)."""

    image_size: int
    use_depth: bool
    use_points: bool
    num_points: int | None

    def cli(self) -> list[str]:
        flags = [f"--env.image_size={self.image_size}", f"--env.use_depth={str(self.use_depth).lower()}",
                 f"--env.use_points={str(self.use_points).lower()}"]
        return flags + ([f"--env.num_points={self.num_points}"] if self.num_points else [])


def env_flags_from_checkpoint(checkpoint: Path) -> EnvFlags:
    """Read `config.json`'s input features: the RGB camera's size, whether depth and points are inputs."""
    path = checkpoint / "config.json"
    try:
        features = json.loads(path.read_text())["input_features"]
    except (OSError, json.JSONDecodeError, KeyError, TypeError) as exc:
        raise SystemExit(f"{path}: cannot read the policy's input_features ({exc}); expected a LeRobot pretrained_model folder") from exc
    rgb = [f for k, f in features.items() if k.startswith("observation.images.") and f.get("shape", [0])[0] == 3]
    if not rgb:
        raise SystemExit(f"{path}: no 3-channel camera among the input features {sorted(features)}; our envs give observation.images.rgb")
    _, h, w = rgb[0]["shape"]
    if h != w:
        raise SystemExit(f"{path}: camera shape {rgb[0]['shape']} is not square; our envs render --env.image_size squares")
    points = features.get("observation.points")
    return EnvFlags(image_size=int(h), use_depth="observation.images.depth" in features,
                    use_points=points is not None, num_points=int(points["shape"][0]) if points else None)


def parse_policies(items: list[str]) -> dict[str, Path]:
    """`NAME=PATH` items -> {name: checkpoint dir}; names unique, each path a pretrained_model folder."""
    out: dict[str, Path] = {}
    for item in items:
        name, sep, path = item.partition("=")
        name = name.strip()
        if not sep or not name or not path:
            raise SystemExit(f"--policy {item!r}: expected NAME=CHECKPOINT_DIR (e.g. sft=outputs/.../pretrained_model)")
        if name == evaluation.EXPERT or name in out:
            raise SystemExit(f"--policy {item!r}: the name {name!r} is {'reserved' if name == evaluation.EXPERT else 'given twice'}")
        evaluation.reward_set(name)  # a grpo[...] name must name known rewards
        ckpt = Path(path)
        if not (ckpt / "config.json").is_file():
            raise SystemExit(f"--policy {item!r}: {ckpt / 'config.json'} not found; give a pretrained_model folder")
        out[name] = ckpt
    return out


def check_held_out(dataset: Path, seeds: range, tasks: list[str]) -> None:
    """Refuse seeds the expert dataset was generated from (its meta/mobilevla_generator.json)."""
    path = dataset / GENERATOR_META
    if not path.is_file():
        raise SystemExit(f"--train-dataset {dataset}: {path} not found (not made by lerobot_mobilevla.envs.generate_dataset)")
    meta = json.loads(path.read_text())
    train = range(int(meta["seed"]), int(meta["seed"]) + int(meta["episodes"]))
    shared = [t for t in tasks if t in meta["tasks"]]
    if shared and range(max(train.start, seeds.start), min(train.stop, seeds.stop)):
        raise SystemExit(f"evaluation seeds {seeds.start}..{seeds.stop - 1} overlap the training seeds {train.start}.."
                         f"{train.stop - 1} of {dataset} for {shared}; raise --seed-offset")


def run_dir_name(policy: str) -> str:
    """A folder name for a policy name (`grpo[movement,action]` -> `grpo_movement_action_`)."""
    return re.sub(r"[^A-Za-z0-9._-]", "_", policy)


def env_type_flags(task: str) -> list[str]:
    return ["--env.type=mobilevla_vln"] if task == "vln" else ["--env.type=mobilevla_quard", f"--env.task={task}"]


def weights_mtime(checkpoint: Path | None) -> int | None:
    """The weights' modification time: a retrained checkpoint at the same path is evaluated again."""
    weights = checkpoint / "model.safetensors" if checkpoint is not None else None
    return weights.stat().st_mtime_ns if weights is not None and weights.is_file() else None


def finished(run: Path, settings: dict) -> bool:
    """True when `run/` holds a completed run with exactly these settings."""
    marker = run / evaluation.RUN_SETTINGS
    return marker.is_file() and json.loads(marker.read_text()) == settings


def lerobot_eval(checkpoint: Path, task: str, flags: EnvFlags, seeds: range, run: Path, args) -> None:
    """One real `lerobot-eval` run into `run/` (episodes = seeds, in order); exits with the log's tail on failure."""
    cmd = [str(BIN / "lerobot-eval"), f"--policy.path={checkpoint}", f"--policy.device={args.device}",
           *env_type_flags(task), *flags.cli(), f"--env.episode_log={(run / evaluation.EPISODE_LOG).resolve()}",
           # the envs of a batch live in this process (SyncVectorEnv): no process start per env on 2 cores;
           # each appends its own seeded episodes to the shared episode log (one O_APPEND write a line)
           f"--eval.n_episodes={len(seeds)}", f"--eval.batch_size={min(args.batch_size, len(seeds))}", "--eval.use_async_envs=false",
           f"--seed={seeds.start}", f"--output_dir={run}", *(f"--policy.{kv}" for kv in args.policy_override)]
    if args.episode_length:
        cmd.append(f"--env.episode_length={args.episode_length}")
    log = run / "eval.log"
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "HF_HUB_OFFLINE": "1"}
    with log.open("w") as out:
        out.write("$ " + " ".join(cmd) + "\n")
        out.flush()
        code = subprocess.run(cmd, stdout=out, stderr=subprocess.STDOUT, env=env).returncode
    if code != 0:
        tail = "".join(log.read_text().splitlines(keepends=True)[-40:])
        raise SystemExit(f"lerobot-eval failed (exit {code}) for {checkpoint} on {task}; log {log}:\n{tail}")


def expert_run(task: str, seeds: range, run: Path, episode_length: int | None) -> None:
    """The scripted expert on the same seeds, through the same env and its episode log (in-process)."""
    from lerobot_mobilevla.envs import MobileVLAEnv, expert_rollout

    env = MobileVLAEnv(suite="vln" if task == "vln" else "quard", task=task, image_size=EXPERT_IMAGE_SIZE,
                       episode_steps=episode_length, episode_log=str(run / evaluation.EPISODE_LOG))
    try:
        for seed in seeds:
            for _ in expert_rollout(env, seed):
                pass
    finally:
        env.close()


def keep_videos(run: Path, count: int) -> list[Path]:
    """Keep the first `count` videos lerobot-eval wrote in `run/videos/` (it writes up to 10); -> kept."""
    videos = sorted((run / "videos").rglob("*.mp4"), key=lambda p: (p.parent.name, int(re.sub(r"\D", "", p.stem) or 0)))
    for extra in videos[count:]:
        extra.unlink()
    return videos[:count]


def header_line(args, episodes: dict[str, int], policies: dict[str, Path]) -> str:
    """results.md's first line: the world, episodes, seeds, and that these are not the paper's benchmarks."""
    parts = []
    if any(t != "vln" for t in episodes):
        parts.append(f"{args.episodes} episodes per QUARD task")
    if "vln" in episodes:
        parts.append(f"{episodes['vln']} VLN episodes")
    longest = max(episodes.values())
    length = f", episodes cut at {args.episode_length} steps" if args.episode_length else ""
    held_out = (f"checked to be disjoint from the training seeds of {args.train_dataset}" if args.train_dataset
                else "held out: the expert dataset's seeds start at 0 by default")
    return (f"Our MuJoCo world, {', '.join(parts)}, seeds {args.seed_offset}..{args.seed_offset + longest - 1} "
            f"({held_out}){length}: not QUARD / R2R-CE numbers. "
            f"Checkpoints: " + ", ".join(f"{n} = `{p}`" for n, p in policies.items()) + ".")


def build_parser() -> argparse.ArgumentParser:
    p = docstring_parser(__doc__)
    p.add_argument("--policy", action="append", default=[], metavar="NAME=CHECKPOINT",
                   help="a checkpoint to evaluate (repeat); names like grpo[movement,action] make the reward ablation table")
    p.add_argument("--out", type=Path, default=Path("outputs/eval"))
    p.add_argument("--episodes", type=int, default=25, help="episodes per QUARD task")
    p.add_argument("--tasks", default="all", help=f"all, or a comma list of {', '.join(ALL_TASKS)}")
    p.add_argument("--vln-episodes", type=int, default=None, help="VLN episodes (default: --episodes; 0 skips VLN)")
    p.add_argument("--seed-offset", type=int, default=10000, help="seed of episode 0 of every task (held out)")
    p.add_argument("--batch-size", type=int, default=1, help="lerobot-eval's --eval.batch_size (parallel envs)")
    p.add_argument("--videos", type=int, default=2, help="videos kept per run (lerobot-eval writes up to 10)")
    p.add_argument("--episode-length", type=int, default=None, help="cap on steps per episode (default: each task's time limit)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--policy-override", action="append", default=[], metavar="KEY=VALUE",
                   help="passed to lerobot-eval as --policy.KEY=VALUE for every checkpoint (repeat), e.g. "
                        "n_action_steps=5: one decision every 5 control steps (the paper's low-rate CoT remedy)")
    p.add_argument("--train-dataset", type=Path, default=None, help="expert dataset root: refuse seeds it was generated from")
    p.add_argument("--no-expert", action="store_true", help="skip the scripted expert's reference row")
    return p


def main(argv: list[str] | None = None) -> dict[str, Path]:
    args = build_parser().parse_args(argv)
    policies = parse_policies(args.policy)
    if not policies:
        raise SystemExit("give at least one --policy NAME=CHECKPOINT")
    if args.episodes < 1 or args.batch_size < 1 or args.videos < 0 or (args.episode_length is not None and args.episode_length < 1):
        raise SystemExit("--episodes and --batch-size must be at least 1, --videos at least 0, --episode-length at least 1")
    vln_episodes = args.episodes if args.vln_episodes is None else args.vln_episodes
    tasks = [t for t in parse_tasks(args.tasks) if t != "vln" or vln_episodes > 0]
    if not tasks:
        raise SystemExit("nothing to evaluate: --tasks vln with --vln-episodes 0")
    episodes = {task: vln_episodes if task == "vln" else args.episodes for task in tasks}
    seeds = {task: range(args.seed_offset, args.seed_offset + n) for task, n in episodes.items()}
    if args.train_dataset is not None:
        for task in tasks:
            check_held_out(args.train_dataset, seeds[task], [task])
    flags = {name: env_flags_from_checkpoint(ckpt) for name, ckpt in policies.items()}
    names = [*policies, *([] if args.no_expert else [evaluation.EXPERT])]
    if len({run_dir_name(n) for n in names}) != len(names):
        raise SystemExit(f"policy names {names} collide as folder names; rename one")

    jobs = [(name, task) for name in names for task in tasks]
    runs, videos = [], []
    bar = tqdm(jobs, desc="eval runs", unit="run")
    for name, task in bar:
        bar.set_postfix(policy=name, task=task)
        run = args.out / "runs" / run_dir_name(name) / task
        settings = {"policy": name, "checkpoint": str(policies.get(name, "scripted expert")),
                    "weights_mtime_ns": weights_mtime(policies.get(name)), "task": task,
                    "seeds": [seeds[task].start, seeds[task].stop], "episode_length": args.episode_length, "policy_override": list(args.policy_override)}
        if not finished(run, settings):
            shutil.rmtree(run, ignore_errors=True)
            run.mkdir(parents=True)
            if name == evaluation.EXPERT:
                expert_run(task, seeds[task], run, args.episode_length)
            else:
                lerobot_eval(policies[name], task, flags[name], seeds[task], run, args)
            (run / evaluation.RUN_SETTINGS).write_text(json.dumps(settings, indent=1))
        result = evaluation.load_run(run, name, task, seeds[task])
        runs.append(result)
        videos += [str(v.relative_to(args.out)) for v in keep_videos(run, args.videos)]
        bar.set_postfix(policy=name, task=task, success=f"{sum(result.successes)}/{len(result.successes)}")
    results = evaluation.aggregate(runs, names)
    paths = evaluation.write_report(results, args.out, header_line(args, episodes, policies), videos)
    print(paths["markdown"].read_text())
    print("written: " + ", ".join(str(p) for p in paths.values()))
    return paths


if __name__ == "__main__":
    main()
