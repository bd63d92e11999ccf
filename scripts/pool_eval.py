"""Pool `eval.py` results over several held-out seed sets: the QUARD success per task and the average,
weighted by each run's episode count, one row per policy name found in every results.csv given.

    python scripts/pool_eval.py outputs/vit_sft_eval/results.csv outputs/vit_sft_s20000_eval/results.csv ...
    python scripts/pool_eval.py --endings <results.csv> ...   # also: how the episodes ended, per task

`eval.py` writes `results.csv` rows `policy,table,metric,value,episodes` (episodes: of the whole QUARD
table, tasks x episodes per task). Prints a Markdown table: per task the pooled success, then the average
over tasks with the half-width of its 95% interval (episodes as independent draws), the pooled QUARD episodes
and the number of seed sets each policy was found in; then each policy's difference from the first one with
its 95% interval. With `--endings`, a second table counts
how each policy's QUARD episodes ended, pooled: successes / failed stops (`stop` away from the goal) /
time-outs, per task and over all tasks, from the run folders beside each results.csv (`runs/<policy>/<task>/`:
`run.json` and the env's `episodes.jsonl`), and a third the median distance from the goal point where the
failed stops ended (m; from the records that log `goal_distance_m`). With `--along POLICY`, a table of each
policy's per-task change from the first and how it lines up with POLICY's change (for example: does a GRPO run
move the tasks the way greedy decoding of its SFT does?).
"""

from __future__ import annotations

import csv
import statistics
from collections import defaultdict
from pathlib import Path

from lerobot_mobilevla import metrics
from lerobot_mobilevla.cli import docstring_parser
from lerobot_mobilevla.evaluation import (
    ENDINGS,
    QUARD_COLUMNS,
    RUN_SETTINGS,
    episode_endings,
)

TASK_ORDER = tuple(c for c in QUARD_COLUMNS if c != "Average")  # the paper's task columns


def read_quard_rows(path: Path) -> list[dict]:
    """The `quard` rows of one results.csv; ValueError naming the file and the missing column."""
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    for column in ("policy", "table", "metric", "value", "episodes"):
        if rows and column not in rows[0]:
            raise ValueError(f"{path}: no {column!r} column (expected eval.py's results.csv: policy,table,metric,value,episodes)")
    return [row for row in rows if row["table"] == "quard"]


def pool(paths: list[Path]) -> tuple[dict[str, dict[str, float]], dict[str, int], dict[str, dict[str, float]]]:
    """-> ({policy: {task: pooled success}}, {policy: seed sets found in}, {policy: {task: episodes}});
    success weighted by episodes. A task row's `episodes` is its set's whole QUARD count, so one task's
    episodes in a set are that count over the set's tasks (eval.py runs the same number per task)."""
    successes: dict[str, dict[str, float]] = defaultdict(lambda: defaultdict(float))
    episodes: dict[str, dict[str, float]] = defaultdict(lambda: defaultdict(float))
    found: dict[str, int] = defaultdict(int)
    for path in paths:
        rows: dict[str, list[dict]] = defaultdict(list)
        for row in read_quard_rows(path):
            if row["metric"] != "Average":
                rows[row["policy"]].append(row)
        for policy, tasks in rows.items():
            for row in tasks:
                n = float(row["episodes"]) / len(tasks)
                successes[policy][row["metric"]] += float(row["value"]) * n
                episodes[policy][row["metric"]] += n
            found[policy] += 1
    pooled = {policy: {task: successes[policy][task] / episodes[policy][task] for task in successes[policy]}
              for policy in successes}
    return pooled, dict(found), {policy: dict(counts) for policy, counts in episodes.items()}


def pool_endings(paths: list[Path]) -> tuple[dict[str, dict[str, dict[str, int]]], dict[str, dict[str, list[float]]]]:
    """-> ({policy: {task: {ending: episodes}}} summed, {policy: {task: goal distances (m) of the failed stops
    whose records have one}}) over the QUARD run folders beside each results.csv."""
    counts: dict[str, dict[str, dict[str, int]]] = defaultdict(lambda: defaultdict(lambda: dict.fromkeys(ENDINGS, 0)))
    stop_distances: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    for path in paths:
        run_records = sorted((path.parent / "runs").glob(f"*/*/{RUN_SETTINGS}"))
        if not run_records:
            raise ValueError(f"{path.parent / 'runs'}: no eval.py run folders (*/*/{RUN_SETTINGS}) beside {path.name}")
        for record in run_records:
            policy, task, endings, distances = episode_endings(record.parent)
            if task == "vln":
                continue
            for ending, n in endings.items():
                counts[policy][task][ending] += n
            stop_distances[policy][task] += distances
    return counts, stop_distances


def task_table(title: str, per_task: dict[str, dict[str, object]], policies: list[str], cell, total) -> str:
    """A Markdown table, one row per policy: `cell(value)` for each QUARD task any policy has (env names,
    the paper's order), then `cell(total(values))` over its tasks; `per_task[policy][task]` -> value."""
    tasks = [name for name, _ in metrics.QUARD_ORDER if any(per_task[p].get(name) for p in policies)]
    lines = [f"| policy ({title}) | " + " | ".join(tasks) + " | all tasks |", "|---" * (len(tasks) + 2) + "|"]
    for policy in policies:
        values = [per_task[policy][t] for t in tasks if t in per_task[policy]]
        cells = [cell(per_task[policy][t]) if t in per_task[policy] else "-" for t in tasks]
        lines.append(f"| {policy} | " + " | ".join([*cells, cell(total(values))]) + " |")
    return "\n".join(lines)


def endings_markdown(counts: dict[str, dict[str, dict[str, int]]], policies: list[str]) -> str:
    """Cells `successes / failed stops / time-outs` per task and over all tasks."""
    return task_table(" / ".join(ENDINGS), counts, policies, cell=lambda c: " / ".join(str(c[e]) for e in ENDINGS),
                      total=lambda cs: {e: sum(c[e] for c in cs) for e in ENDINGS})


def stop_distances_markdown(distances: dict[str, dict[str, list[float]]], policies: list[str]) -> str:
    """Cells `median m (failed stops with a logged distance)` of where the failed stops ended, from the goal
    point; `-` where none logged one (runs before the env's `goal_distance_m`)."""
    return task_table("failed stops: median goal distance m (n)", distances, policies,
                      cell=lambda ds: f"{statistics.median(ds):.2f} ({len(ds)})" if ds else "-",
                      total=lambda dss: [d for ds in dss for d in ds])


def markdown(pooled: dict[str, dict[str, float]], found: dict[str, int], episodes: dict[str, dict[str, float]]) -> str:
    """Per policy: pooled success per task, the average with its 95% half-width, seed sets; then each policy's
    difference from the first one with its 95% interval (`metrics.difference_interval`)."""
    tasks = [t for t in TASK_ORDER if any(t in row for row in pooled.values())]
    lines = ["| policy | " + " | ".join(tasks) + " | **Average** | ± 95% | episodes | seed sets |", "|---" * (len(tasks) + 5) + "|"]
    averages, errors = {}, {}
    for policy, row in pooled.items():
        present = [t for t in tasks if t in row]
        averages[policy] = sum(row[t] for t in present) / len(present)
        errors[policy] = metrics.average_rate_standard_error((row[t], episodes[policy][t]) for t in present)
        cells = " | ".join(f"{row[t]:.3f}" if t in row else "-" for t in tasks)
        lines.append(f"| {policy} | {cells} | **{averages[policy]:.3f}** | {metrics.Z_95 * errors[policy]:.3f} | "
                     f"{sum(episodes[policy].values()):.0f} | {found[policy]} |")
    names = list(pooled)
    if len(names) > 1:
        lines.append("")
    for policy in names[1:]:
        diff, half = metrics.difference_interval(averages[policy], errors[policy], averages[names[0]], errors[names[0]])
        lines.append(f"- {policy} - {names[0]}: {100 * diff:+.1f} points ({metrics.interval_text(diff, half)}; episodes taken as independent)")
    return "\n".join(lines)


def along_markdown(pooled: dict[str, dict[str, float]], reference: str) -> str:
    """How each policy's per-task change from the first policy lines up with `reference`'s change: the change
    d_p (success points per task), its cosine with d_ref and its projection (d_p . d_ref) / |d_ref|^2 (1 = as far
    along d_ref as `reference` itself). ValueError when `reference` is not pooled or did not change."""
    names = list(pooled)
    if reference not in pooled or reference == names[0]:
        raise ValueError(f"--along {reference}: expected one of the pooled policies after the first {names[:1]}, got {names}")
    tasks = [t for t in TASK_ORDER if all(t in row for row in pooled.values())]

    def change(policy: str) -> list[float]:
        return [pooled[policy][t] - pooled[names[0]][t] for t in tasks]

    d_ref = change(reference)
    ref_norm2 = sum(x * x for x in d_ref)
    if ref_norm2 == 0:
        raise ValueError(f"--along {reference}: its per-task successes equal {names[0]}'s, so there is no direction")
    lines = [f"| policy (change from {names[0]}, points) | " + " | ".join(tasks) + f" | cosine with {reference}'s | along {reference}'s |",
             "|---" * (len(tasks) + 3) + "|"]
    for policy in names[1:]:
        d = change(policy)
        dot, norm = sum(x * y for x, y in zip(d, d_ref, strict=True)), sum(x * x for x in d) ** 0.5
        cosine = f"{dot / (norm * ref_norm2 ** 0.5):+.2f}" if norm else "-"
        lines.append(f"| {policy} | " + " | ".join(f"{100 * x:+.1f}" for x in d) + f" | {cosine} | {dot / ref_norm2:+.2f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = docstring_parser(__doc__)
    parser.add_argument("results", nargs="+", type=Path, help="eval.py results.csv files (one per seed set)")
    parser.add_argument("--endings", action="store_true",
                        help="also count successes / failed stops / time-outs per task from the runs beside each results.csv")
    parser.add_argument("--along", metavar="POLICY",
                        help="also compare every policy's per-task change from the first with POLICY's change (cosine, projection)")
    args = parser.parse_args(argv)
    for path in args.results:
        if not path.is_file():
            raise SystemExit(f"{path}: no such results.csv")
    try:
        pooled, found, episodes = pool(args.results)
        endings, stop_distances = pool_endings(args.results) if args.endings else (None, None)
        along = along_markdown(pooled, args.along) if args.along else None
    except ValueError as exc:
        raise SystemExit(str(exc)) from exc
    print(markdown(pooled, found, episodes))
    if along is not None:
        print()
        print(along)
    if endings is not None:
        print()
        print(endings_markdown(endings, [p for p in pooled if p in endings]))
        logged = [p for p in pooled if any(stop_distances[p].values())]
        if logged:
            print()
            print(stop_distances_markdown(stop_distances, logged))


if __name__ == "__main__":
    main()
