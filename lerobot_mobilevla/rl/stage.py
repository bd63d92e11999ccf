"""The GRPO stage as a command: SFT checkpoint in, GRPO checkpoint (LeRobot `pretrained_model`) out.

    python -m lerobot_mobilevla.rl.stage --policy-path=outputs/tiny/sft/step/checkpoints/last/pretrained_model \\
        --dataset-root=outputs/tiny/data --repo-id=local/tiny_sim --output-dir=outputs/tiny/grpo \\
        --config-json='{"max_steps": 50, "num_generations": 4, "samples_per_step": 2, "rewards": ["movement", "format"]}'

`--config-json` is the preset's "grpo" section: any `GRPOConfig` field (`num_generations`,
`samples_per_step`, `max_steps`, `max_completion_length`, `temperature`, `beta`, `epsilon`,
`learning_rate`, `num_iterations`, `save_steps`, `seed`, ...) plus these stage keys:

- `mode`: "offline" (the paper's: prompts and ground truth from the dataset's step-level frames),
  "online" (rollouts in the MuJoCo world, `lerobot_mobilevla.rl.rollouts`), "visited" (the states the
  current policy visits in the MuJoCo world, labelled by the scripted expert: `lerobot_mobilevla.rl.visited`)
  "mixed" (offline and visited steps in turn: odd steps the dataset's frames, even steps the visited
  states; needs the dataset as offline does) or "episodes" (each group N whole sampled episodes from one
  seeded start, rewarded by the episode's success and progress: `lerobot_mobilevla.rl.episodes`); `--mode`
  overrides it.
- `rewards`: the reward functions that count (the ablation switch). Every function of the mode is still
  computed and logged; the others are switched off. Offline, visited and mixed: "movement", "action",
  "format" (default all); online: "success", "progress", "format" (default all); episodes: those (default
  all three) and the opt-in "failed_stop" (-1 for an episode that ended with a stop away from the goal; with
  `reward_weights` {"failed_stop": 0.5} a failed stop scores -0.5, a time-out 0, a success 1) and
  "stop_choice" (per decision: 1 for a stop where stopping succeeds or going on where it would not, 0 for a
  stop away from the goal or a missed stop) and "near_stop" (exp(-d / near_stop_scale_m) for an episode that
  ended with a stop d m from the goal, 0 for a time-out); visited: the paper's three (default) and the opt-in
  "stated_distance" (exp(-|error| / 1 m) of the goal distance the reasoning states against the true one) and
  "stated_bearing" (exp(-|error| / 30 degrees) of its stated bearing), see `visited`.
- `reward_weights`: `{name: weight}` (default 1 each).
- `lora`: `{"r", "alpha", "dropout", "target_modules", "init_seed"}` of the NEW adapter (default r=16, alpha=32,
  0.05; `init_seed`, the seed of its random init, default the run's `seed`: give runs of other seeds one
  `init_seed` to start them from one adapter, as averaging their weights wants, `weight_average`).
- `trainable`: "adapter" (default, the paper's: only a new LoRA adapter on the LLM; the reference is the model
  with it disabled) or "all" (every weight, the RGB / depth / point towers and the projector too; the
  reference is a frozen copy of the SFT model, also on resume).
- `online`: `rollouts.OnlineSettings` fields (`suite`, `task`: a QUARD task, a comma-separated list or "all", `hold_steps`, `seed`);
  in visited and mixed mode also `max_decisions`, `starts_per_episode`, `only_target_in_view`,
  `deciding_states_first` and `rollout_temperature` (`visited.VisitedSettings`);
  in episodes mode `max_decisions`, `decisions_per_episode`, `keep_last_decision` and `near_stop_scale_m`
  (`episodes.EpisodeSettings`).
- `device`: where to train (default: the checkpoint's).

Several processes: `accelerate launch --multi_gpu --num_processes N -m lerobot_mobilevla.rl.stage ...` (the same
arguments; `--multi_gpu` also on CPU, where it runs gloo): each rank generates its share of every step's
`samples_per_step` groups (a multiple of N), Accelerate reduces the gradients, rank 0 writes what follows
(`lerobot_mobilevla.rl.distributed`). `--wandb` also logs each step to Weights & Biases (`wandb_logger`).

Outputs in `--output-dir`: `pretrained_model/` (loadable by `lerobot-eval --policy.path` and
`MobileVLAR1Policy.from_pretrained`), `grpo_log.jsonl` (one line per step), `grpo_progress.json` (the last
saved step), `grpo_summary.json` (steps, first/last mean of each reward component, wall time, peak RSS);
visited and mixed mode also `visited_rounds.jsonl` (per round of the policy's own episodes: decisions, stops,
successes, states with the target out of view); episodes mode `episodes.jsonl` (per step: its sampled
episodes, decisions, stops, successes, mean progress).
Resume: with `save_steps`, an interrupted run restarts from its last saved step (same config), the adapter
(with `"trainable": "all"`, every weight) reloaded from `pretrained_model/`, the optimiser's moments
restarted. A finished run is not rerun; given a larger `max_steps` (the one key outside a run's identity) it
continues after its last step.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import resource
import sys
import time
from pathlib import Path
from collections.abc import Callable
from typing import Any

from lerobot_mobilevla.cli import docstring_parser

from .grpo import GRPOConfig, config_to_dict

MODES = ("offline", "online", "visited", "mixed", "episodes")
STAGE_KEYS = ("mode", "rewards", "reward_weights", "lora", "trainable", "online", "device")
LOG_NAME, PROGRESS_NAME, SUMMARY_NAME, CHECKPOINT_NAME = "grpo_log.jsonl", "grpo_progress.json", "grpo_summary.json", "pretrained_model"
VISITED_LOG_NAME = "visited_rounds.jsonl"  # visited mode: one line per round of the policy's own episodes
EPISODES_LOG_NAME = "episodes.jsonl"  # episodes mode: one line per step's sampled episodes


#: Rewards computed and logged but enabled only when the config's "rewards" names them.
OPT_IN_REWARDS = ("failed_stop", "stop_choice", "near_stop", "stated_distance", "stated_bearing")


def reward_functions_for(mode: str) -> dict:
    """The reward functions a mode computes, by name in log order: the paper's three where the ground truth is
    an expert command (offline and mixed: the dataset's frames; visited: the states the policy reaches, plus
    stated_distance and stated_bearing); success, progress and format online; those, failed_stop,
    stop_choice and near_stop in episodes mode."""
    if mode == "episodes":
        from .episodes import EPISODE_REWARD_FUNCTIONS

        return EPISODE_REWARD_FUNCTIONS
    if mode == "online":
        from .rollouts import ONLINE_REWARD_FUNCTIONS

        return ONLINE_REWARD_FUNCTIONS
    if mode == "visited":
        from .visited import VISITED_REWARD_FUNCTIONS

        return VISITED_REWARD_FUNCTIONS
    from lerobot_mobilevla.rewards import REWARD_FUNCTIONS

    return REWARD_FUNCTIONS


def reward_names_for(mode: str) -> tuple[str, ...]:
    """Every reward function a mode computes, in log order."""
    return tuple(reward_functions_for(mode))


@dataclasses.dataclass
class StageSettings:
    """The parsed `--config-json`: the loop's `GRPOConfig` and what the stage itself reads."""

    mode: str
    grpo: GRPOConfig
    reward_names: tuple[str, ...]
    lora: dict
    online: dict
    device: str | None
    trainable: str = "adapter"


def parse_stage_config(raw: dict[str, Any], mode: str | None = None) -> StageSettings:
    """Validate the "grpo" section; errors name the key, the value and what was expected."""
    if not isinstance(raw, dict):
        raise ValueError(f"--config-json: expected a JSON object, got {type(raw).__name__}")
    grpo_fields = {f.name for f in dataclasses.fields(GRPOConfig)}
    unknown = sorted(set(raw) - grpo_fields - set(STAGE_KEYS))
    if unknown:
        raise ValueError(f"--config-json: unknown keys {unknown}; expected GRPOConfig fields {sorted(grpo_fields)} or {list(STAGE_KEYS)}")
    mode = mode or raw.get("mode", "offline")
    if mode not in MODES:
        raise ValueError(f"--config-json mode={mode!r}: expected one of {list(MODES)}")
    names = reward_names_for(mode)
    enabled = raw.get("rewards", [name for name in names if name not in OPT_IN_REWARDS])
    if not isinstance(enabled, list) or not enabled or any(name not in names for name in enabled):
        raise ValueError(f"--config-json rewards={enabled!r}: expected a non-empty list of {list(names)} ({mode} mode)")
    weights = raw.get("reward_weights", {})
    if not isinstance(weights, dict) or any(name not in names or not isinstance(w, (int, float)) for name, w in weights.items()):
        raise ValueError(f"--config-json reward_weights={weights!r}: expected {{name: number}} with names from {list(names)}")
    for key in ("lora", "online"):
        if not isinstance(raw.get(key, {}), dict):
            raise ValueError(f"--config-json {key}={raw[key]!r}: expected a JSON object")
    from .policy_bridge import TRAINABLE

    trainable = raw.get("trainable", "adapter")
    if trainable not in TRAINABLE:
        raise ValueError(f"--config-json trainable={trainable!r}: expected one of {list(TRAINABLE)}")
    if "reward_switches" in raw:
        raise ValueError("--config-json reward_switches: give the enabled rewards by name in 'rewards' instead")
    fields = {k: v for k, v in raw.items() if k in grpo_fields and k not in STAGE_KEYS}
    if isinstance(fields.get("adam_betas"), list):
        fields["adam_betas"] = tuple(fields["adam_betas"])
    grpo = GRPOConfig(
        **fields,
        reward_weights=[float(weights.get(name, 1.0)) for name in names],
        reward_switches=[name in enabled for name in names],
    )
    return StageSettings(mode, grpo, names, dict(raw.get("lora", {})), dict(raw.get("online", {})), raw.get("device"), trainable)


def adapter_settings(settings: StageSettings) -> dict:
    """The new adapter's `load_for_grpo` settings: the `lora` section, its init seeded by the run's seed unless
    `lora.init_seed` says otherwise (before, the init drew from torch's unseeded stream: no run repeated)."""
    return {"init_seed": settings.grpo.seed, **settings.lora}


def fingerprint(settings: StageSettings, policy_path: str, dataset_root: str | None) -> str:
    """Identity of a run (config + inputs) so that a resume never mixes two different runs. `max_steps` is not part
    of it: a finished run given more steps continues."""
    ignored = ("log_path", "progress", "log_every", "max_steps")
    payload = {"grpo": {k: v for k, v in config_to_dict(settings.grpo).items() if k not in ignored},
               "mode": settings.mode, "lora": settings.lora, "online": settings.online,
               "policy": str(Path(policy_path).resolve()), "dataset": dataset_root}
    if settings.trainable != "adapter":  # keeps the identity of the runs made before the key existed
        payload["trainable"] = settings.trainable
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


def run_stage(policy_path: str, output_dir: str, settings: StageSettings, dataset_root: str | None = None,
              repo_id: str | None = None, wandb_project: str | None = None) -> dict[str, Any]:
    """Train, save and summarise one GRPO stage (`wandb_project`: also log each step to W&B). -> the summary dict
    (also `grpo_summary.json`; {} on the ranks other than 0 under `accelerate launch`)."""
    import torch

    from .distributed import processes_from_environment, share_bounds, shared_frames, shared_source
    from .grpo import FramePromptSource, InterleavedSource, train_grpo
    from .policy_bridge import (
        bound_rewards,
        frames_to_prompt_batch,
        load_checkpoint,
        load_for_grpo,
        save_checkpoint,
    )

    start = time.perf_counter()
    processes = processes_from_environment(settings.device)  # several under `accelerate launch`; rank 0 writes
    device = settings.device if processes.device is None else str(processes.device)  # cuda:<local rank>, or cpu
    if device is not None and device.startswith("cpu"):
        device = "cpu"
    main_only = (lambda path: path) if processes.is_main else (lambda path: None)
    try:
        share_bounds(settings.grpo.samples_per_step, processes)
    except ValueError as exc:  # e.g. the paper's 5 groups per step on 8 processes
        raise SystemExit(f"{exc}: launch a number of processes that divides it, or change samples_per_step") from exc
    out = Path(output_dir)
    out.mkdir(parents=True, exist_ok=True)
    checkpoint = out / CHECKPOINT_NAME
    progress_path = out / PROGRESS_NAME
    run_id = fingerprint(settings, policy_path, dataset_root)
    done = json.loads(progress_path.read_text()) if progress_path.is_file() else None
    if done is not None and done.get("run") != run_id:
        raise SystemExit(
            f"{progress_path}: written by another run (config or inputs differ: {done.get('run')} != {run_id}); "
            "use a fresh --output-dir or delete it"
        )
    cfg = settings.grpo
    last_step = int(done["step"]) if done is not None and checkpoint.is_dir() else 0
    if last_step >= cfg.max_steps:
        print(f"GRPO stage already finished ({last_step} steps) in {out}; nothing to do")
        return json.loads((out / SUMMARY_NAME).read_text())
    if last_step == 0 and processes.is_main:  # a run that never saved starts over
        for name in (LOG_NAME, VISITED_LOG_NAME, EPISODES_LOG_NAME):
            (out / name).unlink(missing_ok=True)
    reference_model = None  # trainable "adapter": the adapter disabled; "all": a frozen copy made by train_grpo
    if last_step:
        print(f"resuming GRPO after step {last_step} from {checkpoint}")
        policy, pre, post = load_for_grpo(checkpoint, settings.lora, device, fresh_adapter=False,
                                          trainable=settings.trainable)
        if settings.trainable == "all":  # pi_ref stays the SFT model, not the checkpoint resumed from
            reference_model = load_checkpoint(policy_path, device)[0].model
    else:
        policy, pre, post = load_for_grpo(policy_path, adapter_settings(settings), device, trainable=settings.trainable)
    # the world keeps the run's seed (start i is episode seed + i, and a resumed run's sources begin at start
    # last_step * samples_per_step: the starts an uninterrupted run would draw); sampling gets a fresh stream
    world_fields = {"seed": cfg.seed, **settings.online}  # the MuJoCo world's settings (online, visited, episodes)
    cfg = dataclasses.replace(cfg, log_path=out / LOG_NAME, seed=cfg.seed + last_step)

    def offline_source() -> FramePromptSource:
        if dataset_root is None or repo_id is None:
            raise SystemExit(f"--mode {settings.mode} needs --dataset-root and --repo-id (the LeRobotDataset of step-level frames)")
        dataset = policy_dataset(policy.config, repo_id, dataset_root)
        policy.read_history_from(dataset.meta)
        # every rank draws the run's global batch of frames and preprocesses its own share
        return FramePromptSource(dataset, shared_frames(frames_to_prompt_batch(policy, pre), processes), cfg.samples_per_step,
                                 seed=cfg.seed)

    def visited_source() -> Any:
        from .visited import VisitedSettings, VisitedStateSource

        share = share_bounds(cfg.samples_per_step, processes)  # each rank its own rounds of the policy's episodes
        own = {**world_fields, "seed": processes.seed_for(world_fields["seed"])}
        return VisitedStateSource(policy, pre, VisitedSettings(**own), share.stop - share.start, first_round=last_step,
                                  log_path=main_only(out / VISITED_LOG_NAME))

    generate_fn = None
    if settings.mode == "offline":
        source = offline_source()
    elif settings.mode == "visited":
        source = visited_source()
    elif settings.mode == "mixed":
        source = InterleavedSource(offline_source(), visited_source())
    elif settings.mode == "episodes":
        from .episodes import EpisodeSettings, EpisodeWorld

        world = EpisodeWorld(policy, pre, EpisodeSettings(**world_fields), log_path=main_only(out / EPISODES_LOG_NAME),
                             first_step=last_step + 1)  # under several processes the log holds rank 0's share
        source = shared_source(world.start_source(cfg.samples_per_step, first_start=last_step * cfg.samples_per_step), processes)
        generate_fn = world.generate_fn
    else:
        from .rollouts import OnlineSettings, RolloutWorld

        try:  # settings the world refuses (e.g. a policy with past frames) end the CLI with their message
            world = RolloutWorld(policy, pre, OnlineSettings(**world_fields))
        except ValueError as exc:
            raise SystemExit(f"--mode online, {policy_path}: {exc}") from exc
        source = shared_source(world.start_source(cfg.samples_per_step, first_start=last_step * cfg.samples_per_step), processes)
        generate_fn = world.generate_fn
    rewards = bound_rewards(reward_functions_for(settings.mode), settings.reward_names, policy)

    def save(step: int) -> None:
        run_device = policy.config.device  # cuda:<rank> during the run; the checkpoint records the device type
        policy.config.device = run_device if run_device is None else str(torch.device(run_device).type)
        save_checkpoint(policy, pre, post, checkpoint)
        policy.config.device = run_device
        progress_path.write_text(json.dumps({"run": run_id, "step": step, "max_steps": cfg.max_steps}))

    kwargs = {} if generate_fn is None else {"generate_fn": generate_fn}
    if wandb_project and processes.is_main:
        kwargs["on_log"] = wandb_logger(wandb_project, run_id, out, {"mode": settings.mode, "grpo": config_to_dict(cfg),
                                                                      "world_size": processes.world_size})
    train_grpo(policy.model, policy.tokenizer, source, rewards, cfg, save_fn=save, first_step=last_step + 1,
               reference_model=reference_model, processes=processes, **kwargs)
    if not processes.is_main:
        return {}
    if "on_log" in kwargs:
        import wandb

        wandb.finish()
    summary = summarize(out / LOG_NAME, settings.reward_names, time.perf_counter() - start)
    summary.update(mode=settings.mode, checkpoint=str(checkpoint), config=config_to_dict(settings.grpo),
                   rewards_enabled=[n for n, on in zip(settings.reward_names, settings.grpo.reward_switches) if on])
    (out / SUMMARY_NAME).write_text(json.dumps(summary, indent=2, default=str))
    return summary


def main(argv: list[str] | None = None) -> None:
    parser = docstring_parser(__doc__)
    parser.add_argument("--policy-path", required=True, help="the SFT checkpoint (a pretrained_model directory)")
    parser.add_argument("--dataset-root", default=None, help="the LeRobotDataset root (offline mode)")
    parser.add_argument("--repo-id", default=None, help="its repo id (offline mode)")
    parser.add_argument("--output-dir", required=True)
    parser.add_argument("--config-json", default="{}", help="the preset's 'grpo' section as JSON (see above)")
    parser.add_argument("--mode", choices=MODES, default=None, help="overrides the config's mode")
    parser.add_argument("--wandb", action="store_true", help="also log each step to Weights & Biases (WANDB_MODE: online, offline)")
    parser.add_argument("--wandb-project", default="mobilevla-r1", help="the W&B project (with --wandb)")
    args = parser.parse_args(argv)
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    try:
        raw = json.loads(args.config_json)
    except json.JSONDecodeError as exc:
        raise SystemExit(f"--config-json is not valid JSON ({exc}): {args.config_json[:200]!r}") from exc
    try:
        settings = parse_stage_config(raw, args.mode)
    except ValueError as exc:
        raise SystemExit(str(exc)) from exc
    summary = run_stage(args.policy_path, args.output_dir, settings, args.dataset_root, args.repo_id,
                        args.wandb_project if args.wandb else None)
    if not summary:  # a rank other than 0 under `accelerate launch`: rank 0 reports
        return
    first, last = summary["first"], summary["last"]
    print(f"GRPO {summary['steps']} steps in {summary['wall_s']:.0f} s; reward {first['reward']:.3f} -> {last['reward']:.3f}; "
          f"checkpoint {summary['checkpoint']}")
    sys.stdout.flush()


if __name__ == "__main__":
    main()
