"""Would the policy succeed if its reasoning stated the true goal, or if its failed stops were vetoed? Closed-loop
success with the goal sentence of its own reasoning replaced by the truth, or its stops short of success sampled
again, beside its success as it is.

    python research/oracle_reasoning.py --policy-path checkpoints/tiny_scenes_stop_sft [--tasks all] [--starts 25] \\
        [--copies 2] [--seed 10000] [--temperature 0.7] [--hold-steps 5] [--modes own true-goal true-stop] \\
        [--veto-tries 4] [--json out.json]

Runs `--starts` episodes a task (world seeds `--seed` + i, i = 0 .. starts-1 over the tasks in turn) `--copies` times
each, all in lockstep (`rl.episodes.EpisodeWorld.run_episodes`, as the episodes mode of GRPO samples them: one
sampled decision held `--hold-steps` control steps, an unparsable answer a stop, the env's own time limit), in
each `--modes` mode:
- own: the policy's completion as it is (its closed-loop success in this harness);
- true-goal: the completion is cut after its goal sentence ("The goal point is 2.4 m away, 16 degrees to my left"),
  that sentence restated with the env's true goal distance and bearing (`cot_text.restated_goal_prefix`, the
  expert CoT's own wording), and the policy writes the rest of the reasoning and the answer from there; its first
  sentence (the stage it thinks it is in) stays its own. A completion with no goal sentence stays as it is.
- goal-head: the same, the sentence restated from the policy's own goal head (`--policy.goal_loss_weight`: its
  reading of the LLM state at the prompt's last token, [distance / 5 m, sin, cos] of the bearing) instead of the
  truth: no privileged input, so a way of deciding the deployed policy could use.
- true-stop: a completion whose answer stops (an unparsable one included: the harness stops on it) where the env's
  own check says a stop would fail (`success_if_stopped`) is sampled again, up to `--veto-tries` times (the last
  draw stands): the most a perfect veto of failed stops gives this policy, its steering as it is.
If true-goal succeeds far more than own, what the policy gets wrong is what it sees (the goal's distance and
bearing, the perception issue 44 is about); if not, it is what it does with it. Printed per mode and task:
success, stops that failed, time-outs, unparsable answers, and the median goal distance of the failed stops
(m), with the 95% interval of the average (episodes as independent draws). `--json` writes the figures.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from pathlib import Path

import numpy as np
import torch

from lerobot_mobilevla.cli import docstring_parser

MODES = ("own", "true-goal", "goal-head", "true-stop")


def padded(rows: list[list[int]], pad: int, left: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """Token id rows -> (ids, mask) (B, max(1, longest)) long, padded with `pad` on the left or the right."""
    width = max(1, max(map(len, rows)))
    ids = torch.full((len(rows), width), pad, dtype=torch.long)
    mask = torch.zeros((len(rows), width), dtype=torch.long)
    for r, row in enumerate(rows):
        cols = slice(width - len(row), width) if left else slice(0, len(row))
        ids[r, cols] = torch.tensor(row, dtype=torch.long)
        mask[r, cols] = 1
    return ids, mask


def env_truth(envs: list, _groups) -> list[tuple[float, float]]:
    """The true-goal mode's goal: each env's goal distance (m) and bearing (deg, left +) now."""
    return [(env.goal_distance(), env.goal_bearing_deg()) for env in envs]


def goal_head_reading(policy):
    """The goal-head mode's goal: the policy's goal head on the LLM state at each prompt's last token (the
    training's `goal_loss` reads the same place) -> (distance m, bearing deg) per row."""
    from lerobot_mobilevla.policy.modeling_mobilevla_r1 import GOAL_DISTANCE_SCALE_M

    if policy.goal_head is None:
        raise SystemExit("--modes goal-head: the checkpoint has no goal head (trained with --policy.goal_loss_weight=0)")

    @torch.no_grad()
    def read(_envs: list, groups) -> list[tuple[float, float]]:
        out = policy.model(input_ids=groups.prompt_ids, attention_mask=groups.prompt_mask, logits_to_keep=1,
                           output_hidden_states=True, **groups.extras)
        head = policy.goal_head(out.hidden_states[policy.config.goal_head_layer][:, -1].float())  # left-padded prompts
        distance = (head[:, 0] * GOAL_DISTANCE_SCALE_M).clamp(min=0.0)
        bearing = torch.rad2deg(torch.atan2(head[:, 1], head[:, 2]))
        return list(zip(distance.tolist(), bearing.tolist(), strict=True))

    return read


def restated_goal_sampler(policy, cfg, goal):
    """A mode's `sample(batch, envs)` for `run_episodes`: the policy's completions, each with its goal sentence
    restated from `goal(envs, groups)` ((distance m, bearing deg) per row) and the rest generated again after it
    (one more `generate` call for the rows that have one)."""
    from lerobot_mobilevla.envs.cot_text import restated_goal_prefix
    from lerobot_mobilevla.rl.grpo import Groups, PromptBatch, generate_groups, pad_token_id

    tokenizer = policy.tokenizer
    pad = pad_token_id(tokenizer)

    def sample(batch: PromptBatch, envs: list) -> Groups:
        first = generate_groups(policy.model, tokenizer, batch, cfg, num_generations=1)
        prefixes = [restated_goal_prefix(text, distance, bearing)
                    for text, (distance, bearing) in zip(first.completions, goal(envs, first), strict=True)]
        rows = [i for i, p in enumerate(prefixes) if p is not None]
        if not rows:
            return first
        prefix_ids = [tokenizer(prefixes[i], add_special_tokens=False)["input_ids"] for i in rows]
        prompts = [first.prompt_ids[i][first.prompt_mask[i].bool()].tolist() + ids for i, ids in zip(rows, prefix_ids, strict=True)]
        input_ids, mask = padded(prompts, pad, left=True)  # left-padded, as generate_groups requires
        extras = {k: v[rows] for k, v in first.extras.items()}
        rest = generate_groups(policy.model, tokenizer, PromptBatch({"input_ids": input_ids, "attention_mask": mask, **extras},
                                                                    [batch.prompts[i] for i in rows], {}),
                               dataclasses.replace(cfg, max_completion_length=max(1, cfg.max_completion_length - min(map(len, prefix_ids)))),
                               num_generations=1)
        completions = list(first.completions)
        ids = [first.completion_ids[i][first.completion_mask[i].bool()].tolist() for i in range(len(completions))]
        for r, i in enumerate(rows):
            completions[i] = prefixes[i] + rest.completions[r]
            ids[i] = prefix_ids[r] + rest.completion_ids[r][rest.completion_mask[r].bool()].tolist()
        c_ids, c_mask = padded(ids, pad, left=False)
        return first._replace(completion_ids=c_ids, completion_mask=c_mask, completions=completions)

    return sample


def failing_stops(completions: list[str], envs: list, config) -> list[int]:
    """The rows whose answer stops (by the harness's parse: an unparsable answer stops too) where a stop would
    fail (`env.success_if_stopped()` False); `config`: the policy's (its actions and limits)."""
    from lerobot_mobilevla import cot

    stop = config.actions.index("stop")
    return [i for i, text in enumerate(completions)
            if int(cot.parse_completion(text, config.actions, config.limits).as_vector()[3]) == stop
            and not envs[i].success_if_stopped()]


def stop_veto_sampler(policy, cfg, tries: int):
    """The true-stop mode's `sample(batch, envs)`: the policy's completions, each of `failing_stops` sampled again
    for its row alone, up to `tries` times (the last draw stands)."""
    from lerobot_mobilevla.rl.grpo import PromptBatch, generate_groups, pad_token_id

    tokenizer = policy.tokenizer

    def sample(batch: PromptBatch, envs: list):
        first = generate_groups(policy.model, tokenizer, batch, cfg, num_generations=1)
        completions = list(first.completions)
        ids = [first.completion_ids[i][first.completion_mask[i].bool()].tolist() for i in range(len(completions))]
        for _ in range(tries):
            rows = failing_stops(completions, envs, policy.config)
            if not rows:
                break
            again = generate_groups(policy.model, tokenizer, PromptBatch({k: v[rows] for k, v in batch.model_inputs.items()},
                                                                         [batch.prompts[i] for i in rows], {}),
                                    cfg, num_generations=1)
            for r, i in enumerate(rows):
                completions[i] = again.completions[r]
                ids[i] = again.completion_ids[r][again.completion_mask[r].bool()].tolist()
        c_ids, c_mask = padded(ids, pad_token_id(tokenizer), left=False)
        return first._replace(completion_ids=c_ids, completion_mask=c_mask, completions=completions)

    return sample


def summarise(episodes: list) -> dict:
    """Sampled episodes -> success rate, failed stops, time-outs, unparsable stops and the failed stops' median
    goal distance (m)."""
    failed = [e.end_distance for e in episodes if e.failed_stop]
    return {"episodes": len(episodes), "success": float(np.mean([e.success for e in episodes])),
            "failed_stops": len(failed), "time_outs": sum(not e.stopped for e in episodes),
            "unparsable_stops": sum(e.unparsable_stop for e in episodes),
            "failed_stop_median_m": float(np.median(failed)) if failed else float("nan")}


def main(argv: list[str] | None = None) -> dict:
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from lerobot_mobilevla.envs.quard import QUARD_TASKS
    from lerobot_mobilevla.rl.episodes import EpisodeStart, EpisodeWorld
    from lerobot_mobilevla.rl.grpo import GRPOConfig
    from lerobot_mobilevla.rl.policy_bridge import load_checkpoint_for_cli
    from lerobot_mobilevla.rl.stage_config import EpisodesConfig

    parser = docstring_parser(__doc__)
    parser.add_argument("--policy-path", type=Path, required=True, help="a mobilevla_r1 pretrained_model directory")
    parser.add_argument("--tasks", default="all", help=f"all ({', '.join(QUARD_TASKS)}) or a comma list of QUARD tasks")
    parser.add_argument("--starts", type=int, default=25, help="world seeds a task")
    parser.add_argument("--copies", type=int, default=2, help="sampled episodes a start (at least 2)")
    parser.add_argument("--seed", type=int, default=10000, help="the first world seed (held out: the evaluations' 10000)")
    parser.add_argument("--temperature", type=float, default=0.7, help="sampling temperature (the evaluations': 0.7)")
    parser.add_argument("--hold-steps", type=int, default=5, help="control steps a decision is held (n_action_steps)")
    parser.add_argument("--round", type=int, default=12, help="starts run in lockstep at once")
    parser.add_argument("--modes", nargs="+", default=list(MODES), help=f"some of {', '.join(MODES)}")
    parser.add_argument("--veto-tries", type=int, default=4, help="true-stop: draws again for a stop short of success")
    parser.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = parser.parse_args(argv)
    if unknown := set(args.modes) - set(MODES):
        raise SystemExit(f"--modes: unknown {sorted(unknown)}; expected some of {', '.join(MODES)}")
    if args.starts < 1 or args.copies < 2 or args.round < 1 or args.hold_steps < 1 or args.veto_tries < 1:
        raise SystemExit("--starts, --round, --hold-steps and --veto-tries must be at least 1, --copies at least 2")
    policy, pre, _ = load_checkpoint_for_cli(args.policy_path)
    try:
        settings = EpisodesConfig(task=args.tasks, hold_steps=args.hold_steps, max_decisions=10**4)
    except ValueError as exc:
        raise SystemExit(f"--tasks: {exc}") from exc
    cfg = GRPOConfig(num_generations=args.copies, temperature=args.temperature, top_p=policy.config.top_p,
                     max_completion_length=policy.config.max_new_tokens, progress=False)
    tasks = settings.tasks
    starts = [EpisodeStart(task, args.seed + i) for i in range(args.starts) for task in tasks]
    world = EpisodeWorld(policy, pre, settings, seed=args.seed)
    figures: dict[str, dict] = {}
    for mode in args.modes:
        torch.manual_seed(args.seed)  # the same sampling stream for every mode
        sample = {"own": lambda: None,  # run_episodes' own sampling
                  "true-goal": lambda: restated_goal_sampler(policy, cfg, env_truth),
                  "goal-head": lambda: restated_goal_sampler(policy, cfg, goal_head_reading(policy)),
                  "true-stop": lambda: stop_veto_sampler(policy, cfg, args.veto_tries)}[mode]()
        began, episodes = time.perf_counter(), []
        for r in range(0, len(starts), args.round):
            episodes += world.run_episodes(policy.model, policy.tokenizer, starts[r:r + args.round], cfg, sample=sample)
            print(f"{mode}: {len(episodes)} / {len(starts) * args.copies} episodes, {time.perf_counter() - began:.0f} s", flush=True)
        figures[mode] = {task: summarise([e for e in episodes if e.start.task == task]) for task in tasks}
        figures[mode]["all"] = summarise(episodes)
        figures[mode]["all"]["task_average"] = float(np.mean([figures[mode][t]["success"] for t in tasks]))
        figures[mode]["all"]["wall_s"] = time.perf_counter() - began
    world.close()

    print(f"\n{args.policy_path}: {args.starts} starts x {args.copies} copies a task, seeds from {args.seed}, T {args.temperature}")
    print("| mode | " + " | ".join(tasks) + " | average (95% interval) | failed stops / time-outs / unparsable | failed stops' median distance (m) |")
    print("|---|" + "---|" * (len(tasks) + 3))
    for mode, rows in figures.items():
        n = rows["all"]["episodes"]
        p = rows["all"]["task_average"]
        half = 1.96 * math.sqrt(max(p * (1 - p), 1e-12) / n)
        print(f"| {mode} | " + " | ".join(f"{rows[t]['success']:.3f}" for t in tasks) + f" | {p:.3f} ± {half:.3f} | "
              f"{rows['all']['failed_stops']} / {rows['all']['time_outs']} / {rows['all']['unparsable_stops']} | "
              f"{rows['all']['failed_stop_median_m']:.2f} |")
    result = {"settings": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()}, "figures": figures}
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
