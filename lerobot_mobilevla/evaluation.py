"""The paper's tables for our MuJoCo world, from finished evaluation runs: QUARD success per task and the
average, VLN metrics (NE, OS, SR, SPL, nDTW), the GRPO reward ablation; as Markdown, CSV and bar charts.

A run is one (policy, task) folder written by `eval.py`: LeRobot's `eval_info.json` (success per episode,
in seed order from `--seed`) and the env's `episodes.jsonl` (one record per finished seeded episode, see
`MobileVLAEnv.episode_record`; VLN metrics come only from there). A run without `eval_info.json` (the
scripted expert's, run in-process) takes its success from `episodes.jsonl`.
Rates are fractions in [0, 1] here; the Markdown shows QUARD as fractions (2 decimals) and VLN rates as
percentages (1 decimal) with NE in metres, as the paper's tables do.
"""

from __future__ import annotations

import csv
import json
import math
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from lerobot_mobilevla import metrics
from lerobot_mobilevla.rewards import REWARD_FUNCTIONS

EVAL_INFO = "eval_info.json"
EPISODE_LOG = "episodes.jsonl"
RUN_SETTINGS = "run.json"  # eval.py's record of a finished run: policy, checkpoint, task, seeds [first, end), ...
VLN_COLUMNS = ("NE", "OS", "SR", "SPL", "nDTW")  # the paper's R2R-CE columns (plus RxR's nDTW)
QUARD_COLUMNS = (*(label for _, label in metrics.QUARD_ORDER), "Average")
REWARDS = tuple(REWARD_FUNCTIONS)  # ("movement", "action", "format"): the ablation's R_m, R_action, R_format
EXPERT = "expert"


@dataclass
class RunResult:
    """One (policy, task) run: success per episode and, for VLN, the per-episode metrics (seed order)."""

    policy: str
    task: str  # a QUARD task or "vln"
    seeds: list[int]
    successes: list[bool]
    vln: list[dict[str, float]] | None = None


@dataclass
class Results:
    """Every run's aggregate, policies in display order."""

    policies: list[str]
    quard: dict[str, dict[str, float]] = field(default_factory=dict)  # policy -> {"Go to": rate, ..., "Average"}
    vln: dict[str, dict[str, float]] = field(default_factory=dict)  # policy -> {"NE": m, "OS": rate, ...}
    episodes: dict[str, dict[str, int]] = field(default_factory=dict)  # policy -> task -> episodes


def read_eval_info(path: Path) -> list[bool]:
    """Success per episode from a `lerobot-eval` eval_info.json (LeRobot 0.6.1: `per_task[i].metrics.successes`)."""
    try:
        info = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: cannot read LeRobot's eval info ({exc})") from exc
    tasks = info.get("per_task") if isinstance(info, dict) else None
    if not isinstance(tasks, list) or not tasks:
        raise ValueError(f"{path}: expected lerobot-eval's eval_info.json with a non-empty 'per_task' list, "
                         f"got keys {sorted(info) if isinstance(info, dict) else type(info).__name__}")
    successes: list[bool] = []
    for k, task in enumerate(tasks):
        values = task.get("metrics", {}).get("successes") if isinstance(task, dict) else None
        if not isinstance(values, list) or not all(isinstance(v, bool) for v in values):
            raise ValueError(f"{path}: per_task[{k}].metrics.successes must be a list of booleans, got {values!r}")
        successes.extend(values)
    return successes


def read_episode_log(path: Path) -> dict[int, dict]:
    """`episodes.jsonl` -> {seed: record}; the first record of a seed wins (a rerun appends, never replaces)."""
    records: dict[int, dict] = {}
    for n, line in enumerate(Path(path).read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}:{n}: not a JSON line ({exc})") from exc
        if not isinstance(rec, dict) or not isinstance(rec.get("seed"), int) or not isinstance(rec.get("is_success"), bool):
            raise ValueError(f"{path}:{n}: expected an object with an integer 'seed' and a boolean 'is_success', got {line[:200]!r}")
        vln = rec.get("vln_metrics")
        if vln is not None:
            missing = [k for k in VLN_COLUMNS if not isinstance(vln.get(k), (int, float))]
            if missing:
                raise ValueError(f"{path}:{n}: vln_metrics lacks numeric {missing}")
        records.setdefault(rec["seed"], rec)
    return records


ENDINGS = ("success", "failed stop", "time-out")  # a stop that succeeds, a stop that does not, the time limit


def episode_ending(is_success: bool, called_stop: bool) -> str:
    """How an episode ended, one of `ENDINGS`: a success, else a failed stop where the policy called stop, else
    a time-out (the time limit or the decision budget)."""
    return "success" if is_success else "failed stop" if called_stop else "time-out"


def episode_endings(run_dir: Path) -> tuple[str, str, dict[str, int], list[float]]:
    """A finished `eval.py` run folder -> (policy, task, {ending: episodes} over `ENDINGS`, the goal distances
    in m where its failed stops ended), from its `run.json` (policy, task, seeds [first, end)) and
    `episodes.jsonl` (`called_stop`, `is_success` per seed; `goal_distance_m` where the env logged it)."""
    run_dir = Path(run_dir)
    settings_path = run_dir / RUN_SETTINGS
    try:
        settings = json.loads(settings_path.read_text())
        policy, task, (first, end) = settings["policy"], settings["task"], settings["seeds"]
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{settings_path}: expected eval.py's run record with 'policy', 'task' and 'seeds' [first, end]") from exc
    log_path = run_dir / EPISODE_LOG
    log = read_episode_log(log_path) if log_path.is_file() else {}
    absent = [seed for seed in range(first, end) if seed not in log or not isinstance(log[seed].get("called_stop"), bool)]
    if absent:
        raise ValueError(f"{log_path}: no record with a boolean 'called_stop' for seeds {absent[:5]} of {first}..{end - 1}")
    counts = dict.fromkeys(ENDINGS, 0)
    stop_distances = []
    for seed in range(first, end):
        record = log[seed]
        ending = episode_ending(record["is_success"], record["called_stop"])
        counts[ending] += 1
        if ending == "failed stop" and isinstance(record.get("goal_distance_m"), (int, float)):
            stop_distances.append(float(record["goal_distance_m"]))
    return policy, task, counts, stop_distances


def load_run(run_dir: Path, policy: str, task: str, seeds: Sequence[int]) -> RunResult:
    """Read one run folder; episode i of `eval_info.json` is seed `seeds[i]` (lerobot-eval counts up from --seed)."""
    run_dir = Path(run_dir)
    seeds = [int(s) for s in seeds]
    log_path = run_dir / EPISODE_LOG
    log = read_episode_log(log_path) if log_path.is_file() else {}
    info_path = run_dir / EVAL_INFO
    if info_path.is_file():
        successes = read_eval_info(info_path)
        if len(successes) != len(seeds):
            raise ValueError(f"{info_path}: {len(successes)} episodes, expected {len(seeds)} (seeds {seeds[0]}..{seeds[-1]})")
        for seed, ok in zip(seeds, successes, strict=True):
            if seed in log and log[seed]["is_success"] != ok:
                raise ValueError(f"{run_dir}: seed {seed} is a success in one of {EVAL_INFO} / {EPISODE_LOG} and not in the other")
    else:
        absent = [s for s in seeds if s not in log]
        if absent:
            raise ValueError(f"{run_dir}: neither {EVAL_INFO} nor {EPISODE_LOG} records for seeds {absent[:5]}")
        successes = [bool(log[s]["is_success"]) for s in seeds]
    vln = None
    if task == "vln":
        absent = [s for s in seeds if "vln_metrics" not in log.get(s, {})]
        if absent:
            raise ValueError(f"{log_path}: no vln_metrics for seeds {absent[:5]} (was the env given --env.episode_log?)")
        vln = [{k: float(log[s]["vln_metrics"][k]) for k in VLN_COLUMNS} for s in seeds]
    return RunResult(policy, task, seeds, successes, vln)


def aggregate(runs: Iterable[RunResult], policies: Sequence[str] | None = None) -> Results:
    """Per policy: the QUARD success table (`metrics.quard_success_table`) and the mean VLN metrics
    (`metrics.aggregate_vln`). `policies` fixes the row order (default: first appearance)."""
    runs = list(runs)
    order = list(policies) if policies is not None else list(dict.fromkeys(r.policy for r in runs))
    out = Results(policies=order)
    for name in order:
        mine = [r for r in runs if r.policy == name]
        quard = [(r.task, ok) for r in mine if r.task != "vln" for ok in r.successes]
        if quard:
            out.quard[name] = metrics.quard_success_table(quard)
        vln = [ep for r in mine if r.task == "vln" for ep in (r.vln or [])]
        if vln:
            out.vln[name] = metrics.aggregate_vln(vln)
        out.episodes[name] = {r.task: len(r.successes) for r in mine}
    return out


# ----- the reward ablation -----
def reward_set(policy: str) -> frozenset[str] | None:
    """The GRPO rewards a policy name states: `sft` -> {} (the SFT-only row), `grpo` -> all three,
    `grpo[movement,action]` (or `+`-joined) -> those; None for any other name."""
    if policy == "sft":
        return frozenset()
    if policy == "grpo":
        return frozenset(REWARDS)
    m = re.fullmatch(r"grpo\[([a-z_,+ ]*)\]", policy)
    if m is None:
        return None
    names = frozenset(n.strip() for n in re.split(r"[,+]", m.group(1)) if n.strip())
    unknown = sorted(names - set(REWARDS))
    if unknown or not names:
        raise ValueError(f"policy name {policy!r}: rewards {unknown or 'none'} not among {', '.join(REWARDS)}")
    return names


def _ablation_order(rewards: frozenset[str]) -> tuple:
    """Sort key of the paper's rows: by count, then movement before action before format."""
    return (len(rewards), *(0 if r in rewards else 1 for r in REWARDS))


def ablation_rows(results: Results) -> list[tuple[str, frozenset[str]]]:
    """(policy, rewards) of the ablation, in the paper's order (SFT only, singles, pairs, all three); empty
    unless some policy is named `grpo[...]`."""
    named = [(p, reward_set(p)) for p in results.policies]
    rows = [(p, r) for p, r in named if r is not None]
    if not any(p.startswith("grpo[") for p, _ in rows):
        return []
    return sorted(rows, key=lambda row: _ablation_order(row[1]))


# ----- rendering -----
def _cell(value: float | None, fmt: str) -> str:
    return "-" if value is None or (isinstance(value, float) and math.isnan(value)) else format(value, fmt)


def _vln_cell(column: str, value: float | None) -> str:
    return _cell(value, ".2f") if column == "NE" else _cell(None if value is None else 100 * value, ".1f")


def _md_table(head: Sequence[str], rows: Iterable[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


def quard_markdown(results: Results) -> str:
    """The paper's QUARD table layout: Method | Distinguish | Go to | Go avoid | Go through | Crawl | Unload | Average."""
    rows = [[p, *(_cell(results.quard[p].get(c), ".2f") for c in QUARD_COLUMNS)] for p in results.policies if p in results.quard]
    return _md_table(["Method", *QUARD_COLUMNS], rows)


def vln_markdown(results: Results) -> str:
    """The paper's R2R-CE columns: Method | NE (m) | OS | SR | SPL | nDTW (rates in %)."""
    rows = [[p, *(_vln_cell(c, results.vln[p].get(c)) for c in VLN_COLUMNS)] for p in results.policies if p in results.vln]
    return _md_table(["Method", "NE (m) ↓", "OS (%) ↑", "SR (%) ↑", "SPL (%) ↑", "nDTW (%) ↑"], rows)


def ablation_markdown(results: Results) -> str:
    """The paper's reward-decomposition layout (R_m, R_action, R_format marks, SR, SPL) plus our QUARD average."""
    rows = []
    for policy, rewards in ablation_rows(results):
        vln = results.vln.get(policy, {})
        marks = ["✓" if r in rewards else "✗" for r in REWARDS]
        rows.append([*marks, _vln_cell("SR", vln.get("SR")), _vln_cell("SPL", vln.get("SPL")),
                     _cell(results.quard.get(policy, {}).get("Average"), ".2f"), policy])
    return _md_table(["R_m", "R_action", "R_format", "SR (%) ↑", "SPL (%) ↑", "QUARD Avg ↑", "checkpoint"], rows) if rows else ""


def quard_average_standard_error(results: Results, policy: str) -> float:
    """`metrics.average_rate_standard_error` of a policy's QUARD average, from its per-task rates and episodes."""
    rates, episodes = results.quard[policy], results.episodes[policy]
    return metrics.average_rate_standard_error((rates[label], episodes[task]) for task, label in metrics.QUARD_ORDER if label in rates)


def comparison_lines(results: Results) -> list[str]:
    """Plain-language differences of the QUARD average: each policy against the first one (with the 95%
    interval of the difference, the two policies' episodes taken as independent) and against the expert."""
    avg = {p: t["Average"] for p, t in results.quard.items() if "Average" in t}
    policies = [p for p in results.policies if p in avg and p != EXPERT]
    lines = []
    for p in policies[1:]:
        first = policies[0]
        diff, half = metrics.difference_interval(avg[p], quard_average_standard_error(results, p),
                                                 avg[first], quard_average_standard_error(results, first))
        lines.append(f"- {p}: QUARD average {100 * diff:+.1f} points against {first} ({metrics.interval_text(diff, half)}, "
                     "episodes taken as independent)")
    if EXPERT in avg:
        for p in policies:
            lines.append(f"- {p}: {100 * (avg[EXPERT] - avg[p]):.1f} points below the expert's QUARD average ({avg[EXPERT]:.2f})")
    return lines


def report_markdown(results: Results, header: str, videos: Sequence[str] = ()) -> str:
    """The whole results.md: header line, QUARD table, VLN table, ablation (when named), comparisons, videos."""
    parts = [f"# Evaluation results\n\n{header}\n"]
    if results.quard:
        parts.append("## QUARD tasks (success rate)\n\n" + quard_markdown(results) + "\n")
    if results.vln:
        parts.append("## VLN (R2R-CE metrics)\n\n" + vln_markdown(results) + "\n")
    ablation = ablation_markdown(results)
    if ablation:
        parts.append("## Reward ablation (GRPO)\n\n" + ablation + "\n")
    lines = comparison_lines(results)
    if lines:
        parts.append("## Differences\n\n" + "\n".join(lines) + "\n")
    if videos:
        parts.append("## Videos\n\n" + "\n".join(f"- {v}" for v in videos) + "\n")
    return "\n".join(parts)


def write_csv(results: Results, path: Path) -> None:
    """Long format, one metric a row: policy, table (quard|vln), metric, value (fractions; NE in m), episodes."""
    with Path(path).open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["policy", "table", "metric", "value", "episodes"])
        for p in results.policies:
            eps = results.episodes.get(p, {})
            quard_eps = sum(n for t, n in eps.items() if t != "vln")
            for metric, value in results.quard.get(p, {}).items():
                writer.writerow([p, "quard", metric, f"{value:.6f}", quard_eps])
            for metric in VLN_COLUMNS:
                if metric in results.vln.get(p, {}):
                    writer.writerow([p, "vln", metric, f"{results.vln[p][metric]:.6f}", eps.get("vln", 0)])


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _bars(ax, groups: Sequence[str], series: dict[str, list[float]], ylabel: str, top: float | None) -> None:
    """Grouped bars on `ax`: one group per x label, one bar per series (policy)."""
    width = 0.8 / max(1, len(series))
    for k, (name, values) in enumerate(series.items()):
        xs = [i + (k - (len(series) - 1) / 2) * width for i in range(len(groups))]
        ax.bar(xs, values, width, label=name)
    ax.set_xticks(range(len(groups)), groups)
    ax.set_ylabel(ylabel)
    if top is not None:
        ax.set_ylim(0, top)


def plot_quard(results: Results, path: Path) -> None:
    """quard_success.png: success per QUARD task (and the average) per policy."""
    plt = _pyplot()
    columns = [c for c in QUARD_COLUMNS if any(c in t for t in results.quard.values())]
    series = {p: [results.quard[p].get(c, 0.0) for c in columns] for p in results.policies if p in results.quard}
    fig, ax = plt.subplots(figsize=(max(6.0, 1.2 * len(columns) + 2), 4.0))
    _bars(ax, columns, series, "success rate", 1.0)
    ax.set_title("QUARD tasks, our MuJoCo world")
    ax.legend(fontsize="small")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_vln(results: Results, path: Path) -> None:
    """vln_metrics.png: OS, SR, SPL, nDTW (%) per policy on the left, NE (m) on the right."""
    plt = _pyplot()
    rates = [c for c in VLN_COLUMNS if c != "NE"]
    names = [p for p in results.policies if p in results.vln]
    fig, (left, right) = plt.subplots(1, 2, figsize=(9.0, 4.0), gridspec_kw={"width_ratios": [4, 1.3]})
    _bars(left, rates, {p: [100 * results.vln[p][c] for c in rates] for p in names}, "%", 100.0)
    _bars(right, ["NE"], {p: [results.vln[p]["NE"]] for p in names}, "metres (lower is better)", None)
    left.set_title("VLN, our MuJoCo world")
    left.legend(fontsize="small")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def write_report(results: Results, out_dir: Path, header: str, videos: Sequence[str] = ()) -> dict[str, Path]:
    """results.md, results.csv, quard_success.png, vln_metrics.png (charts only for tables present)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {"markdown": out_dir / "results.md", "csv": out_dir / "results.csv"}
    paths["markdown"].write_text(report_markdown(results, header, videos))
    write_csv(results, paths["csv"])
    if results.quard:
        paths["quard_png"] = out_dir / "quard_success.png"
        plot_quard(results, paths["quard_png"])
    if results.vln:
        paths["vln_png"] = out_dir / "vln_metrics.png"
        plot_vln(results, paths["vln_png"])
    return paths
