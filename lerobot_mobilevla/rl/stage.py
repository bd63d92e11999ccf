"""The GRPO stage as a command: SFT checkpoint in, GRPO checkpoint (LeRobot `pretrained_model`) out.

    python -m lerobot_mobilevla.rl.stage --policy_path=outputs/tiny/sft/step/checkpoints/last/pretrained_model \\
        --output_dir=outputs/tiny/grpo --offline.dataset_root=outputs/tiny/data --offline.repo_id=local/tiny_sim \\
        --grpo.max_steps=50 --grpo.num_generations=4 --grpo.samples_per_step=2 --offline.rewards='[movement, format]'
    python -m lerobot_mobilevla.rl.stage --config_path=grpo.json --policy_path=... --output_dir=...

Settings: `stage_config.StageConfig` (`--help` lists every field with its default; `--config_path` reads them from
a JSON file, a preset's "grpo" section, and the command line overrides it). Two modes: "offline" (the paper's:
prompts and ground truth from the dataset's step-level frames, rewards movement, action, format) and "episodes"
(each group N whole sampled episodes from one seeded start in the MuJoCo world, rewards success, progress,
format: `lerobot_mobilevla.rl.episodes`). Every reward function of the mode is computed and logged; the mode's
`rewards` say which count (the ablation switch), its `reward_weights` their weights.

One run (`rounds=1`, `runs_per_round=[1]`), written in `output_dir`: `pretrained_model/` (loadable by
`lerobot-eval --policy.path` and `MobileVLAR1Policy.from_pretrained`), `grpo_log.jsonl` (one line per step),
`grpo_progress.json` (the last saved step), `grpo_summary.json` (steps, first/last mean of each reward component,
wall time, peak RSS); episodes mode also `episodes.jsonl` (per step: its sampled episodes, decisions, stops,
successes, mean progress). Resume: with `grpo.save_steps`, an interrupted run restarts from its last saved step
(same config), the adapter reloaded from `pretrained_model/`, the optimiser's moments restarted. A finished run
is not rerun; given a larger `grpo.max_steps` (the one key outside a run's identity) it continues after its
last step.

Rounds (the soup recipe, docs/EXPERIMENTS.md): round r runs `runs_per_round` GRPO runs from one adapter init
(`lora.init_seed`, default `grpo.seed`) with the seeds grpo.seed + (r - 1) * round_seed_step + k * run_seed_step
(k = 0, 1, ...), each in `output_dir/round_<r>/seed_<seed>/`, starting from round r - 1's weight average
(round 1: `policy_path`); their average (`weight_average`) is `output_dir/round_<r>/soup/`, the last round's
`output_dir/pretrained_model/`. `rounds.json` records the runs and averages. Resumable: a finished run or average
is not redone, an interrupted run resumes as above.

Several processes (one run only): `accelerate launch --multi_gpu --num_processes N -m lerobot_mobilevla.rl.stage
...` (the same arguments; `--multi_gpu` also on CPU, where it runs gloo): each rank generates its share of every
step's `samples_per_step` groups (a multiple of N), Accelerate reduces the gradients, rank 0 writes
(`lerobot_mobilevla.rl.distributed`). `--wandb=true` also logs each step to Weights & Biases (`wandb_logger`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import resource
import shutil
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from .grpo import config_to_dict
from .stage_config import StageConfig, check_arguments, config_error, load_stage_file

LOG_NAME, PROGRESS_NAME, SUMMARY_NAME, CHECKPOINT_NAME = "grpo_log.jsonl", "grpo_progress.json", "grpo_summary.json", "pretrained_model"
EPISODES_LOG_NAME = "episodes.jsonl"  # episodes mode: one line per step's sampled episodes
ROUNDS_NAME = "rounds.json"  # rounds: the runs and weight averages made


def reward_functions_for(mode: str) -> dict:
    """The reward functions a mode computes, by name in log order: the paper's three offline (the dataset's
    frames), success, progress and format in episodes mode."""
    if mode == "episodes":
        from .episodes import EPISODE_REWARD_FUNCTIONS

        return EPISODE_REWARD_FUNCTIONS
    from lerobot_mobilevla.rewards import REWARD_FUNCTIONS

    return REWARD_FUNCTIONS


def fingerprint(cfg: StageConfig) -> str:
    """Identity of a run (config + inputs) so that a resume never mixes two different runs. `max_steps` is not part
    of it: a finished run given more steps continues."""
    ignored = ("log_path", "progress", "log_every", "max_steps")
    payload = {"grpo": {k: v for k, v in config_to_dict(cfg.loop_config()).items() if k not in ignored},
               "mode": cfg.mode, cfg.mode: dataclasses.asdict(cfg.mode_settings),
               "lora": cfg.lora.settings(cfg.grpo.seed), "policy": str(Path(cfg.policy_path).resolve())}
    return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()[:16]


def summarize(log_path: Path, reward_names: tuple[str, ...], wall_s: float) -> dict[str, Any]:
    """`grpo_summary.json`: steps, first/last-window mean of each reward (10% of the steps, >= 1), wall, RSS."""
    by_step: dict[int, dict] = {}
    for line in log_path.read_text().splitlines() if log_path.is_file() else []:
        if line.strip():
            record = json.loads(line)
            by_step[int(record["step"])] = record  # a resumed step overwrites the interrupted one
    records = [by_step[s] for s in sorted(by_step)]
    window = max(1, len(records) // 10)
    keys = [f"rewards/{name}_reward" for name in reward_names] + ["reward", "kl", "completion_length"]

    def mean(rows: list[dict], key: str) -> float | None:
        values = [r[key] for r in rows if key in r]
        return sum(values) / len(values) if values else None

    return {
        "steps": len(records),
        "window": window,
        "first": {key: mean(records[:window], key) for key in keys},
        "last": {key: mean(records[-window:], key) for key in keys},
        "step_time_s": mean(records, "step_time_s"),
        "generation_time_s": mean(records, "generation_time_s"),  # of it, sampling the groups (episodes: and their rows)
        "wall_s": wall_s,
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
    }


def policy_dataset(policy_config: Any, repo_id: str, root: str | Path) -> Any:
    """The LeRobotDataset at `root` as `lerobot-train` reads it for this policy: with its delta timestamps,
    so that a policy with past frames (`num_frames > 1`) gets (T, C, H, W) RGB per frame."""
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata(repo_id, root=root)
    return LeRobotDataset(repo_id, root=root, delta_timestamps=resolve_delta_timestamps(policy_config, meta))


def wandb_logger(project: str, run_id: str, out: Path, config: dict[str, Any]) -> Callable[[dict], None]:
    """`train_grpo`'s `on_log` sending each step's record to Weights & Biases under `grpo/` (the reward components,
    reward, kl, clip_ratio, completion and loss lengths, frac_reward_zero_std = groups without spread, loss, grad
    norm, times); mode from `WANDB_MODE` (online, offline, disabled), files under `out/wandb`. The W&B run id
    is the run's fingerprint, so a resumed run continues its W&B run."""
    import wandb

    run = wandb.init(project=project, id=f"grpo-{run_id}", resume="allow", dir=str(out), config=config, job_type="grpo")

    def log(record: dict) -> None:
        run.log({f"grpo/{key}": value for key, value in record.items() if key != "step"}, step=int(record["step"]))

    return log


def run_stage(cfg: StageConfig) -> dict[str, Any]:
    """Train, save and summarise one GRPO run of `cfg` in `cfg.output_dir` -> the summary dict (also
    `grpo_summary.json`; {} on the ranks other than 0 under `accelerate launch`)."""
    import torch

    from .distributed import processes_from_environment, share_bounds, shared_frames, shared_source
    from .grpo import FramePromptSource, train_grpo
    from .policy_bridge import bound_rewards, frames_to_prompt_batch, load_for_grpo, save_checkpoint

    start = time.perf_counter()
    processes = processes_from_environment(cfg.device)  # several under `accelerate launch`; rank 0 writes
    device = cfg.device if processes.device is None else str(processes.device)  # cuda:<local rank>, or cpu
    if device is not None and device.startswith("cpu"):
        device = "cpu"
    main_only = (lambda path: path) if processes.is_main else (lambda path: None)
    loop = cfg.loop_config()
    try:
        share_bounds(loop.samples_per_step, processes)
    except ValueError as exc:  # e.g. the paper's 5 groups per step on 8 processes
        raise SystemExit(f"{exc}: launch a number of processes that divides it, or change grpo.samples_per_step") from exc
    out = Path(cfg.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    checkpoint = out / CHECKPOINT_NAME
    progress_path = out / PROGRESS_NAME
    run_id = fingerprint(cfg)
    done = json.loads(progress_path.read_text()) if progress_path.is_file() else None
    if done is not None and done.get("run") != run_id:
        raise SystemExit(
            f"{progress_path}: written by another run (config or inputs differ: {done.get('run')} != {run_id}); "
            "use a fresh --output_dir or delete it"
        )
    last_step = int(done["step"]) if done is not None and checkpoint.is_dir() else 0
    if last_step >= loop.max_steps:
        print(f"GRPO stage already finished ({last_step} steps) in {out}; nothing to do")
        return json.loads((out / SUMMARY_NAME).read_text())
    if last_step == 0 and processes.is_main:  # a run that never saved starts over
        for name in (LOG_NAME, EPISODES_LOG_NAME):
            (out / name).unlink(missing_ok=True)
    if last_step:
        print(f"resuming GRPO after step {last_step} from {checkpoint}")
        policy, pre, post = load_for_grpo(checkpoint, None, device, fresh_adapter=False)
    else:
        policy, pre, post = load_for_grpo(cfg.policy_path, cfg.lora.settings(cfg.grpo.seed), device)
    # the world keeps the run's seed (start i is episode seed + i, and a resumed run's sources begin at start
    # last_step * samples_per_step: the starts an uninterrupted run would draw); sampling gets a fresh stream
    loop = dataclasses.replace(loop, log_path=out / LOG_NAME, seed=cfg.grpo.seed + last_step)

    generate_fn = None
    if cfg.mode == "offline":
        if cfg.offline.dataset_root is None or cfg.offline.repo_id is None:
            raise SystemExit("--mode offline needs --offline.dataset_root and --offline.repo_id (the LeRobotDataset of "
                             "step-level frames)")
        dataset = policy_dataset(policy.config, cfg.offline.repo_id, cfg.offline.dataset_root)
        policy.read_history_from(dataset.meta)
        # every rank draws the run's global batch of frames and preprocesses its own share
        source = FramePromptSource(dataset, shared_frames(frames_to_prompt_batch(policy, pre), processes),
                                   loop.samples_per_step, seed=loop.seed)
    else:
        from .episodes import EpisodeWorld

        world = EpisodeWorld(policy, pre, cfg.episodes, seed=cfg.grpo.seed, log_path=main_only(out / EPISODES_LOG_NAME),
                             first_step=last_step + 1)  # under several processes the log holds rank 0's share
        source = shared_source(world.start_source(loop.samples_per_step, first_start=last_step * loop.samples_per_step),
                               processes)
        generate_fn = world.generate_fn
    rewards = bound_rewards(reward_functions_for(cfg.mode), cfg.reward_names, policy)

    def save(step: int) -> None:
        run_device = policy.config.device  # cuda:<rank> during the run; the checkpoint records the device type
        policy.config.device = run_device if run_device is None else str(torch.device(run_device).type)
        save_checkpoint(policy, pre, post, checkpoint)
        policy.config.device = run_device
        progress_path.write_text(json.dumps({"run": run_id, "step": step, "max_steps": loop.max_steps}))

    kwargs = {} if generate_fn is None else {"generate_fn": generate_fn}
    if cfg.wandb and processes.is_main:
        kwargs["on_log"] = wandb_logger(cfg.wandb_project, run_id, out, {"mode": cfg.mode, "grpo": config_to_dict(loop),
                                                                         "world_size": processes.world_size})
    train_grpo(policy.model, policy.tokenizer, source, rewards, loop, save_fn=save, first_step=last_step + 1,
               processes=processes, **kwargs)
    if not processes.is_main:
        return {}
    if "on_log" in kwargs:
        import wandb

        wandb.finish()
    summary = summarize(out / LOG_NAME, cfg.reward_names, time.perf_counter() - start)
    summary.update(mode=cfg.mode, checkpoint=str(checkpoint), config=config_to_dict(loop),
                   rewards_enabled=[n for n, on in zip(cfg.reward_names, loop.reward_switches, strict=True) if on])
    (out / SUMMARY_NAME).write_text(json.dumps(summary, indent=2, default=str))
    return summary


def round_runs(cfg: StageConfig, round_index: int, policy_path: str) -> list[StageConfig]:
    """The runs of round `round_index` (1-based) from `policy_path`: one adapter init, seeds grpo.seed +
    (round_index - 1) * round_seed_step + k * run_seed_step, each in `output_dir/round_<r>/seed_<seed>`."""
    init_seed = cfg.grpo.seed if cfg.lora.init_seed is None else cfg.lora.init_seed
    runs = []
    for k in range(cfg.runs_in_round(round_index)):
        seed = cfg.grpo.seed + (round_index - 1) * cfg.round_seed_step + k * cfg.run_seed_step
        runs.append(dataclasses.replace(
            cfg, policy_path=str(policy_path), output_dir=str(Path(cfg.output_dir) / f"round_{round_index}" / f"seed_{seed}"),
            grpo=dataclasses.replace(cfg.grpo, seed=seed), lora=dataclasses.replace(cfg.lora, init_seed=init_seed),
            rounds=1, runs_per_round=[1]))
    return runs


def run_rounds(cfg: StageConfig) -> Path:
    """`cfg.rounds` rounds of same-init runs, each round's runs averaged (`weight_average`) and the average the
    next round's start (module docstring) -> the last round's average, `output_dir/pretrained_model`. A finished
    run or average is skipped, an interrupted run resumes."""
    from .distributed import launched
    from .weight_average import RECORD, average_checkpoints

    if launched():
        raise SystemExit(f"rounds={cfg.rounds}, runs_per_round={cfg.runs_per_round}: rounds run in one process; "
                         "launch one run (rounds=1, runs_per_round=[1]) per accelerate launch instead")
    out = Path(cfg.output_dir)
    start, record = cfg.policy_path, {"policy_path": str(cfg.policy_path), "rounds": []}
    for r in range(1, cfg.rounds + 1):
        runs = round_runs(cfg, r, start)
        for run in runs:
            print(f"round {r}/{cfg.rounds}: GRPO run seed {run.grpo.seed} from {start} -> {run.output_dir}")
            run_stage(run)
        checkpoints = [Path(run.output_dir) / CHECKPOINT_NAME for run in runs]
        soup = out / CHECKPOINT_NAME if r == cfg.rounds else out / f"round_{r}" / "soup"
        if not (soup / RECORD).is_file():
            shutil.rmtree(soup, ignore_errors=True)  # an average interrupted while writing is made again
            if len(checkpoints) == 1:
                shutil.copytree(checkpoints[0], soup)
                (soup / RECORD).write_text(json.dumps({"method": "one run, no average",
                                                       "checkpoints": [str(checkpoints[0])], "weights": [1.0]}, indent=2) + "\n")
            else:
                average_checkpoints(checkpoints, soup)
            print(f"round {r}/{cfg.rounds}: averaged {len(checkpoints)} runs -> {soup}")
        record["rounds"].append({"round": r, "start": str(start), "runs": [run.output_dir for run in runs],
                                 "seeds": [run.grpo.seed for run in runs], "average": str(soup)})
        start = soup
    (out / ROUNDS_NAME).write_text(json.dumps(record, indent=2) + "\n")
    return out / CHECKPOINT_NAME


def parse_arguments(argv: list[str]) -> StageConfig:
    """The command line (draccus; `--config_path` a JSON file of fields) -> `StageConfig`. SystemExit naming the
    field, the file or the removed option (with the git tag that keeps it) on bad input."""
    import draccus

    try:
        check_arguments(argv)
        for arg in argv:
            if arg.startswith("--config_path="):
                load_stage_file(arg.partition("=")[2])
        cfg = draccus.parse(StageConfig, args=argv)
    except (ValueError, draccus.utils.DecodingError, draccus.utils.ParsingError) as exc:
        raise SystemExit(f"lerobot_mobilevla.rl.stage: {config_error(exc)}") from exc
    for name in ("policy_path", "output_dir"):
        if getattr(cfg, name) is None:
            raise SystemExit(f"lerobot_mobilevla.rl.stage: --{name} is required")
    return cfg


def main(argv: list[str] | None = None) -> None:
    cfg = parse_arguments(sys.argv[1:] if argv is None else list(argv))
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    if not cfg.single_run:
        print(f"GRPO rounds done; final checkpoint {run_rounds(cfg)}")
        return
    summary = run_stage(cfg)
    if not summary:  # a rank other than 0 under `accelerate launch`: rank 0 reports
        return
    first, last = summary["first"], summary["last"]
    print(f"GRPO {summary['steps']} steps in {summary['wall_s']:.0f} s; reward {first['reward']:.3f} -> {last['reward']:.3f}; "
          f"checkpoint {summary['checkpoint']}")
    sys.stdout.flush()


if __name__ == "__main__":
    main()
