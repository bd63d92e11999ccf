"""How well a checkpoint's greedy commands agree with the expert at the states the policy itself visits,
split by whether the target is within the camera's view there (the policy reads one frame, no memory).

    python scripts/visited_diagnosis.py --policy-path outputs/scenes_vit/sft/step_more/checkpoints/last/pretrained_model \\
        --rounds 6 --episodes-per-round 6 --seed 10000 --json outputs/visited_diagnosis.json

Runs the visited mode's rounds (`lerobot_mobilevla.rl.visited.VisitedStateSource`: the policy drives its own
MuJoCo episodes, a greedy decision held `--hold-steps` control steps; the scripted expert beside it labels
every decision state, `stop` where stopping would succeed) and keeps every decision state. Per task and in
total: decision states, the share whose target lies outside the camera's field of view, the paper's
movement reward R_m (cosine of the policy's and the expert's [vx, vy, wz]) with the target in view and
out of view, and how often the discrete action agrees. A second table reads the goal geometry each
reasoning states ("The goal point is 2.4 m away, 16 degrees to my left", `envs.cot_text.stated_goal`)
against the true one: the stated distance's median error where the goal is near (< 2 m) and far, and at
the policy's own stops the true and the stated distance, for the stops that failed and those that
succeeded, and how often it stopped at the states where stopping succeeds. Nothing is trained. Seeds: episode `seed + k` of
task `k mod 6` (held out from the training data when `--seed` is, e.g. eval.py's 10000). The last line
compares the scripted expert's own episodes of the same seeds: the share of its control steps (the state
after each) whose target is out of view, i.e. how rare such states are in the data the policy learned from.
"""

from __future__ import annotations

import json
import os
from collections import defaultdict
from pathlib import Path

import numpy as np
from tqdm import tqdm

from lerobot_mobilevla.cli import docstring_parser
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


NEAR_M = 2.0  # goal distances below this count as near in the stated-geometry table


def stated_geometry(states: list, stop_id: int) -> dict[str, dict[str, float | int | None]]:
    """Visited states with `reasoning` -> {task and "all": the share of reasoning texts that state the goal's
    distance; the median |stated - true| distance (m) at near (< NEAR_M) and far states and the median
    bearing error (deg, `visited.bearing_error_deg`); the policy's ending stops that failed and that succeeded (the state is
    labelled `stop`): their count and median true and stated distance (m), and for the failed ones the share
    whose frame shows the target (`VisitedState.target_in_view`); how many states are labelled
    `stop` and the share of them where the policy stopped}. A median over no state is None."""
    from lerobot_mobilevla.envs.cot_text import stated_goal
    from lerobot_mobilevla.rl.visited import bearing_error_deg

    def median(values: list[float]) -> float | None:
        return float(np.median(values)) if values else None

    by_task: dict[str, list] = defaultdict(list)
    for state in states:
        by_task[state.task].append(state)
        by_task["all"].append(state)
    table = {}
    for task, group in by_task.items():
        read = [(s, stated_goal(s.reasoning)) for s in group]
        read = [(s, g) for s, g in read if g is not None]
        near = [abs(g[0] - s.goal_distance) for s, g in read if s.goal_distance < NEAR_M]
        far = [abs(g[0] - s.goal_distance) for s, g in read if s.goal_distance >= NEAR_M]
        bearing = [bearing_error_deg(g[1], s.goal_bearing_deg) for s, g in read]
        stated = {id(s): g[0] for s, g in read}
        stops = [s for s in group if s.ended_by_stop]
        failed = [s for s in stops if s.expert_action_id != stop_id]
        succeeded = [s for s in stops if s.expert_action_id == stop_id]
        labelled = [s for s in group if s.expert_action_id == stop_id]
        policy_stopped = [int(round(float(s.policy_command[3]))) == stop_id for s in labelled]
        table[task] = {
            "decisions": len(group), "stated_share": len(read) / len(group),
            "distance_error_near": median(near), "distance_error_far": median(far), "bearing_error": median(bearing),
            "failed_stops": len(failed), "failed_in_view": float(np.mean([s.target_in_view for s in failed])) if failed else None,
            "failed_true": median([s.goal_distance for s in failed]),
            "failed_stated": median([stated[id(s)] for s in failed if id(s) in stated]),
            "successful_stops": len(succeeded), "successful_true": median([s.goal_distance for s in succeeded]),
            "successful_stated": median([stated[id(s)] for s in succeeded if id(s) in stated]),
            "stop_labelled": len(labelled),
            "stopped_where_labelled": float(np.mean(policy_stopped)) if policy_stopped else None,
        }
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


def stated_markdown(table: dict[str, dict]) -> str:
    def cell(value: float | int | None) -> str:
        return "-" if value is None else (str(value) if isinstance(value, int) else f"{value:.2f}")

    lines = [f"| task | states stating the goal | distance error, goal < {NEAR_M:g} m (m) | farther (m) | bearing error (deg) | "
             "failed stops: n / target in view / true / stated (m) | successful stops: n / true / stated (m) | stop-labelled states: n / policy stopped |",
             "|---|---|---|---|---|---|---|---|"]
    for task in [t for t in table if t != "all"] + ["all"]:
        r = table[task]
        lines.append(f"| {task} | {cell(r['stated_share'])} | {cell(r['distance_error_near'])} | {cell(r['distance_error_far'])} | "
                     f"{cell(r['bearing_error'])} | {r['failed_stops']} / {cell(r['failed_in_view'])} / {cell(r['failed_true'])} / "
                     f"{cell(r['failed_stated'])} | "
                     f"{r['successful_stops']} / {cell(r['successful_true'])} / {cell(r['successful_stated'])} | "
                     f"{r['stop_labelled']} / {cell(r['stopped_where_labelled'])} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = docstring_parser(__doc__)
    parser.add_argument("--policy-path", required=True, type=Path, help="a mobilevla_r1 pretrained_model directory")
    parser.add_argument("--rounds", type=int, default=6, help="rounds of the policy's own episodes")
    parser.add_argument("--episodes-per-round", type=int, default=6, help="episodes run side by side in a round")
    parser.add_argument("--task", default="all", help="a QUARD task, a comma list, or all")
    parser.add_argument("--seed", type=int, default=10000, help="seed of the first episode")
    parser.add_argument("--hold-steps", type=int, default=5, help="control steps each decision is held (eval.py's n_action_steps)")
    parser.add_argument("--max-decisions", type=int, default=60, help="decisions per episode at most")
    parser.add_argument("--temperature", type=float, default=None,
                        help="sample the policy's episodes at this temperature (eval.py's sampled runs: 0.7); "
                             "default: decode as its config says (greedy)")
    parser.add_argument("--json", type=Path, default=None, help="also write the tables here")
    args = parser.parse_args(argv)
    if args.rounds < 1 or args.episodes_per_round < 1:
        raise SystemExit(f"--rounds={args.rounds} --episodes-per-round={args.episodes_per_round}: expected >= 1 each")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from lerobot_mobilevla.rl.policy_bridge import load_checkpoint
    from lerobot_mobilevla.rl.visited import VisitedSettings, VisitedStateSource

    try:
        policy, preprocessor, _ = load_checkpoint(args.policy_path)
        settings = VisitedSettings(task=args.task, hold_steps=args.hold_steps, seed=args.seed,
                                   max_decisions=args.max_decisions, starts_per_episode=args.max_decisions,
                                   rollout_temperature=args.temperature)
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
    stated = stated_geometry(states, policy.config.actions.index("stop"))
    successes = sum(r["successes"] for r in source.rounds_log)
    episodes = sum(r["episodes"] for r in source.rounds_log)
    expert_share = expert_out_of_view_share(policy.config, settings.suite, settings.tasks, [args.seed + k for k in range(episodes)])
    print(markdown(table))
    print()
    print(stated_markdown(stated))
    print(f"\n{successes} of {episodes} episodes succeeded ({args.policy_path}); the expert's own episodes of the same "
          f"seeds have the target out of view after {expert_share:.2f} of their control steps")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"policy": str(args.policy_path), "episodes": episodes, "successes": successes,
                                         "expert_out_of_view": expert_share, "table": table,
                                         "stated_geometry": stated}, indent=2))


if __name__ == "__main__":
    main()
