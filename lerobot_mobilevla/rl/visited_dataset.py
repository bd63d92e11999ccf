"""A LeRobotDataset of the policy's OWN episodes, every frame labelled by the scripted expert (DAgger's
aggregation step, Ross et al. 2011): supervised data at the states the policy reaches, where the expert's
episodes never go.

    python -m lerobot_mobilevla.rl.visited_dataset --policy-path checkpoints/tiny_scenes_stop_sft \\
        --root outputs/dagger/data --repo-id local/dagger_sim --episodes 20 --task all --seed 50000 \\
        [--temperature 0.7] [--slots 12] [--hold-steps 5] [--max-decisions N] [--end-at-expert-stop] [--push-to-hub]

The policy drives (`--slots` episodes side by side, one batched decision for all of them, held
`--hold-steps` control steps, decoded as its config says or sampled at `--temperature`); the scripted
expert runs beside it. At EVERY control step the frame records what the policy saw (RGB, depth, points,
state) and, as its `action`, the expert's label there (`visited.expert_label`: `stop` where stopping now
succeeds, else the expert's command re-planned from where the body is); its step-level CoT is written from
the expert's true facts there (`envs.cot_text`), so the reasoning states the TRUE goal distance and bearing
at the states where the policy misreads them (`scripts/visited_diagnosis.py`). The format is the expert
generator's (`envs.generate_dataset`: same features, `expert.goal`, CoT rows in the language columns), so
`lerobot-train --dataset.root=<root>` trains on it as it does on expert data. The episode-level CoT row
states the policy's outcome. Jobs are (task, seed + k) interleaved over tasks as in the expert generator;
a re-run with the same arguments skips the jobs already run (`meta/mobilevla_visited_jobs.json`; the policy
samples new episodes for the rest). An episode the policy ends after one frame (a stop at its first decision
within one step) is counted but not written: LeRobot's statistics need two frames an episode.
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from tqdm import tqdm

from lerobot_mobilevla.cli import docstring_parser

JOBS_FILE = "meta/mobilevla_visited_jobs.json"  # how many (task, seed) jobs this dataset has run, written or not
MIN_EPISODE_FRAMES = 2  # LeRobot's per-episode statistics need this many frames


def policy_episodes(policy: Any, preprocessor: Any, envs: list, seeds: list[int], hold_steps: int,
                    decoding: dict | None = None, max_decisions: int | None = None,
                    end_at_expert_stop: bool = False, decide: Callable[[list[int], list[dict]], np.ndarray] | None = None,
                    ) -> list[list]:
    """Run one episode per env (`envs[j]` reset with `seeds[j]`) with the policy deciding for all the running
    ones at once, the expert labelling every control step, until the episode ends (a stop, the env's time
    limit), after `max_decisions` decisions, or, with `end_at_expert_stop`, at the first step the expert
    labels `stop` (that frame the episode's last, as the expert's own episodes end) -> per env its
    `StepRecord`s (observation the policy read, the expert's label as `action`, the expert's facts, the
    step's outcome). `decide(running, observations)` -> (len(running), 4) commands for the running envs'
    indices and observations; by default the policy's batched decision (`visited.policy_decisions`)."""
    from lerobot_mobilevla.envs.expert import ScriptedExpert
    from lerobot_mobilevla.envs.rollout import StepRecord

    from .rollouts import EpisodeFrames
    from .visited import expert_label, policy_decisions

    cfg = policy.config
    stop_id = cfg.actions.index("stop")
    observations = [env.reset(seed=seed)[0] for env, seed in zip(envs, seeds)]
    experts = [ScriptedExpert(env.episode, env.world) for env in envs]
    frames = [EpisodeFrames(cfg) for _ in envs]
    for j, obs in enumerate(observations):
        frames[j].seen(obs)
    records: list[list] = [[] for _ in envs]
    if decide is None:
        def decide(running: list[int], seen: list[dict]) -> np.ndarray:
            return policy_decisions(policy, preprocessor, seen, [envs[j].episode.instruction for j in running],
                                    [frames[j].past() for j in running], decoding)
    running = list(range(len(envs)))
    decisions = 0
    while running and (max_decisions is None or decisions < max_decisions):
        decisions += 1
        commands = decide(running, [observations[j] for j in running])
        still = []
        for j, command in zip(running, commands):
            for _ in range(hold_steps):
                label = expert_label(envs[j], experts[j], cfg.actions, cfg.limits)
                facts = experts[j].facts()
                obs, _, terminated, truncated, info = envs[j].step(command)
                records[j].append(StepRecord(observations[j], label, facts, terminated, truncated, info))
                observations[j] = obs
                frames[j].seen(obs)
                if terminated or truncated or (end_at_expert_stop and int(label[3]) == stop_id):
                    break
            else:
                still.append(j)
        running = still
    return records


def generate(policy_path: Path, root: Path, repo_id: str, tasks: list[str], episodes: int, seed: int, slots: int = 12,
             hold_steps: int = 5, temperature: float | None = None, push_to_hub: bool = False, progress: bool = True,
             max_decisions: int | None = None, end_at_expert_stop: bool = False) -> dict:
    """Write (or resume) the dataset -> {"episodes": total written, "frames": added, "success": [(task, policy
    success)] of the jobs this run ran, "skipped": its one-frame episodes}."""
    from lerobot_mobilevla.envs.cot_text import CoTRecorder
    from lerobot_mobilevla.envs.generate_dataset import ALL_TASKS, EpisodeWriter, jobs

    from .policy_bridge import load_checkpoint
    from .rollouts import EnvPool

    policy, preprocessor, _ = load_checkpoint(policy_path)
    policy.eval()
    cfg = policy.config
    pool = EnvPool(cfg, "vln" if tasks == ["vln"] else "quard")
    settings = {"tasks": tasks, "seed": seed, "policy": str(Path(policy_path).resolve()), "hold_steps": hold_steps,
                "temperature": temperature, "episodes": episodes}
    if max_decisions is not None:  # keeps the identity of the datasets made before the option existed
        settings["max_decisions"] = max_decisions
    if end_at_expert_stop:
        settings["end_at_expert_stop"] = True
    writer = EpisodeWriter(root, repo_id, settings, pool.take([tasks[0]])[0], use_depth=cfg.resolved_depth_key is not None,
                           use_points=cfg.has_points_input)
    jobs_path = Path(root) / JOBS_FILE
    jobs_done = json.loads(jobs_path.read_text())["jobs_done"] if jobs_path.is_file() else writer.done
    todo = jobs(tasks, episodes, seed)[jobs_done:]
    torch.manual_seed(seed + jobs_done)  # the sampled decisions of a run (and of a resumed one) follow its seed
    decoding = None if temperature is None else {"do_sample": True, "temperature": temperature}
    frames, results, skipped = 0, [], 0
    bar = tqdm(total=len(todo), desc="policy episodes", unit="ep", disable=not progress)
    try:
        for start in range(0, len(todo), slots):
            chunk = todo[start:start + slots]
            envs = pool.take([task for task, _ in chunk])
            runs = policy_episodes(policy, preprocessor, envs, [s for _, s in chunk], hold_steps, decoding, max_decisions,
                                   end_at_expert_stop)
            for (task, ep_seed), env, records in zip(chunk, envs, runs):  # in job order
                success = bool(records[-1].info.get("is_success", False))
                if len(records) < MIN_EPISODE_FRAMES:
                    skipped += 1
                else:
                    recorder = CoTRecorder(env.episode, writer.fps, np.random.default_rng([ep_seed, ALL_TASKS.index(task), 11]))
                    for n, rec in enumerate(records):
                        recorder.add_step(n, rec.facts, rec.action)
                    writer.write(records, env.task_description, recorder.finish(success, len(records)), f"{task} seed {ep_seed}")
                    frames += len(records)
                jobs_done += 1
                jobs_path.write_text(json.dumps({"jobs_done": jobs_done}))
                results.append((task, success))
                bar.update(1)
                bar.set_postfix(task=task, ok=success)
    finally:
        bar.close()
        pool.close()
    writer.close(push_to_hub)
    return {"episodes": writer.done, "frames": frames, "success": results, "skipped": skipped}


def main(argv: list[str] | None = None) -> None:
    from lerobot_mobilevla.envs.generate_dataset import parse_tasks

    parser = docstring_parser(__doc__)
    parser.add_argument("--policy-path", type=Path, required=True, help="a mobilevla_r1 pretrained_model directory (drives)")
    parser.add_argument("--root", type=Path, required=True, help="the dataset's folder (resumed when it holds one)")
    parser.add_argument("--repo-id", required=True, help="its repo id (local/<name> to keep it local)")
    parser.add_argument("--task", default="all", help="a QUARD task, vln, a comma list, or all (the six QUARD tasks)")
    parser.add_argument("--episodes", type=int, default=2, help="episodes per task")
    parser.add_argument("--seed", type=int, default=50000, help="episode seeds seed, seed + 1, ... (keep them off the eval seeds)")
    parser.add_argument("--slots", type=int, default=12, help="episodes run side by side (one batched decision)")
    parser.add_argument("--hold-steps", type=int, default=5, help="control steps each decision is held (eval.py's n_action_steps)")
    parser.add_argument("--max-decisions", type=int, default=None,
                        help="end an episode after this many decisions (default: at the policy's stop or the env's time limit)")
    parser.add_argument("--temperature", type=float, default=None,
                        help="sample the policy's decisions at this temperature (default: as its config says)")
    parser.add_argument("--end-at-expert-stop", action="store_true",
                        help="end an episode at the first frame the expert labels stop, as the expert's own episodes "
                             "end (one stop label an episode at most; default: run on while the policy does)")
    parser.add_argument("--push-to-hub", action="store_true")
    args = parser.parse_args(argv)
    for name in ("episodes", "slots", "hold_steps"):
        if getattr(args, name) < 1:
            raise SystemExit(f"--{name.replace('_', '-')} {getattr(args, name)}: expected at least 1")
    if args.max_decisions is not None and args.max_decisions < 1:
        raise SystemExit(f"--max-decisions {args.max_decisions}: expected at least 1 (or leave it out)")
    if args.temperature is not None and not args.temperature > 0:
        raise SystemExit(f"--temperature {args.temperature}: expected > 0 (or leave it out)")
    tasks = [t for t in parse_tasks(args.task) if t != "vln"] if args.task == "all" else parse_tasks(args.task)
    if "vln" in tasks and len(tasks) > 1:
        raise SystemExit(f"--task {args.task!r}: vln runs in its own suite; give it alone or only QUARD tasks")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    logging.basicConfig(level=logging.WARNING)
    try:
        out = generate(args.policy_path, args.root, args.repo_id, tasks, args.episodes, args.seed, args.slots,
                       args.hold_steps, args.temperature, args.push_to_hub, max_decisions=args.max_decisions,
                       end_at_expert_stop=args.end_at_expert_stop)
    except FileNotFoundError as exc:
        raise SystemExit(f"--policy-path: {exc}") from exc
    ok = sum(s for _, s in out["success"])
    print(f"dataset {args.root}: {out['episodes']} episodes; this run ran {len(out['success'])} policy episodes "
          f"(policy success {ok}/{len(out['success'])}) and wrote {len(out['success']) - out['skipped']} of them, "
          f"{out['frames']} frames ({out['skipped']} ended after one frame: not written)")


if __name__ == "__main__":
    main()
