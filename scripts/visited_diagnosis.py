"""How well a checkpoint's greedy commands agree with the expert at the states the policy itself visits,
split by whether the target is within the camera's view there (the policy reads one frame, no memory).

    python scripts/visited_diagnosis.py --policy-path outputs/scenes_vit/sft/step_more/checkpoints/last/pretrained_model \\
        --rounds 6 --episodes-per-round 6 --seed 10000 --json outputs/visited_diagnosis.json

Runs the visited mode's rounds (`lerobot_mobilevla.rl.visited.VisitedStateSource`: the policy drives its own
MuJoCo episodes, a greedy decision held `--hold-steps` control steps; the scripted expert beside it labels
every decision state, `stop` where stopping would succeed) and keeps every decision state. Per task and in
total: decision states, the share whose target lies outside the camera's field of view, the paper's
movement reward R_m (cosine of the policy's and the expert's [vx, vy, wz]) with the target in view and
out of view, and how often the discrete action agrees. Nothing is trained. Seeds: episode `seed + k` of
task `k mod 6` (held out from the training data when `--seed` is, e.g. eval.py's 10000). The last line
compares the scripted expert's own episodes of the same seeds: the share of its control steps (the state
after each) whose target is out of view, i.e. how rare such states are in the data the policy learned from.
"""

from __future__ import annotations

import argparse
import json
import os
from collections import defaultdict
from pathlib import Path

import numpy as np
from tqdm import tqdm

from lerobot_mobilevla.rewards import velocity_cosine


def summarize(states: list) -> dict[str, dict[str, float | int | None]]:
    """Visited states with `policy_command` -> {task and "all": decisions, out_of_view share, R_m in view,
    R_m out of view, action agreement}; a mean over no state is None."""
    by_task: dict[str, list] = defaultdict(list)
    for state in states:
        by_task[state.task].append(state)
        by_task["all"].append(state)

    def mean(values: list[float]) -> float | None:
        return float(np.mean(values)) if values else None

    table = {}
    for task, group in by_task.items():
        rm = [velocity_cosine(s.policy_command[:3], s.expert_command[:3]) for s in group]
        in_view = [r for r, s in zip(rm, group) if s.target_in_view]
        out_view = [r for r, s in zip(rm, group) if not s.target_in_view]
        action = [int(round(float(s.policy_command[3]))) == s.expert_action_id for s in group]
        table[task] = {"decisions": len(group), "out_of_view": len(out_view) / len(group), "movement_in_view": mean(in_view),
                       "movement_out_of_view": mean(out_view), "action_agrees": mean([float(a) for a in action])}
    return table


def expert_out_of_view_share(policy_config, suite: str, tasks: tuple[str, ...], seeds: list[int]) -> float:
    """The scripted expert's own episodes of `tasks[k % len(tasks)]`, seed `seeds[k]`, in the env the policy
    reads -> the share of its control steps after which the target is outside the camera's view."""
    from lerobot_mobilevla.envs import expert_rollout
    from lerobot_mobilevla.rl.rollouts import env_for_policy

    envs = {task: env_for_policy(policy_config, suite, task) for task in tasks}
    out = total = 0
    for k, seed in enumerate(seeds):
        env = envs[tasks[k % len(tasks)]]
        for _ in expert_rollout(env, seed):
            out += int(not env.target_in_view())
            total += 1
    for env in envs.values():
        env.close()
    return out / max(total, 1)


def markdown(table: dict[str, dict]) -> str:
    def cell(value: float | None) -> str:
        return "-" if value is None else f"{value:.2f}"

    lines = ["| task | decision states | target out of view | R_m, target in view | R_m, out of view | action agrees |",
             "|---|---|---|---|---|---|"]
    for task in [t for t in table if t != "all"] + ["all"]:
        row = table[task]
        lines.append(f"| {task} | {row['decisions']} | {cell(row['out_of_view'])} | {cell(row['movement_in_view'])} | "
                     f"{cell(row['movement_out_of_view'])} | {cell(row['action_agrees'])} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0], formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog="\n".join(__doc__.splitlines()[2:]))
    parser.add_argument("--policy-path", required=True, type=Path, help="a mobilevla_r1 pretrained_model directory")
    parser.add_argument("--rounds", type=int, default=6, help="rounds of the policy's own episodes")
    parser.add_argument("--episodes-per-round", type=int, default=6, help="episodes run side by side in a round")
    parser.add_argument("--task", default="all", help="a QUARD task, a comma list, or all")
    parser.add_argument("--seed", type=int, default=10000, help="seed of the first episode")
    parser.add_argument("--hold-steps", type=int, default=5, help="control steps each decision is held (eval.py's n_action_steps)")
    parser.add_argument("--max-decisions", type=int, default=60, help="decisions per episode at most")
    parser.add_argument("--json", type=Path, default=None, help="also write the table here")
    args = parser.parse_args(argv)
    if args.rounds < 1 or args.episodes_per_round < 1:
        raise SystemExit(f"--rounds={args.rounds} --episodes-per-round={args.episodes_per_round}: expected >= 1 each")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from lerobot_mobilevla.rl.policy_bridge import load_checkpoint
    from lerobot_mobilevla.rl.visited import VisitedSettings, VisitedStateSource

    try:
        policy, preprocessor, _ = load_checkpoint(args.policy_path)
        settings = VisitedSettings(task=args.task, hold_steps=args.hold_steps, seed=args.seed,
                                   max_decisions=args.max_decisions, starts_per_episode=args.max_decisions)
    except (FileNotFoundError, ValueError) as exc:
        raise SystemExit(str(exc)) from exc
    policy.eval()
    source = VisitedStateSource(policy, preprocessor, settings, args.episodes_per_round)
    states = []
    try:
        for _ in tqdm(range(args.rounds), desc="rounds", unit="round"):
            states += source.run_round()  # every decision state: starts_per_episode = max_decisions
    finally:
        source.close()
    table = summarize(states)
    successes = sum(r["successes"] for r in source.rounds_log)
    episodes = sum(r["episodes"] for r in source.rounds_log)
    expert_share = expert_out_of_view_share(policy.config, settings.suite, settings.tasks, [args.seed + k for k in range(episodes)])
    print(markdown(table))
    print(f"\n{successes} of {episodes} episodes succeeded ({args.policy_path}); the expert's own episodes of the same "
          f"seeds have the target out of view after {expert_share:.2f} of their control steps")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"policy": str(args.policy_path), "episodes": episodes, "successes": successes,
                                         "expert_out_of_view": expert_share, "table": table}, indent=2))


if __name__ == "__main__":
    main()
