"""How much of an episodes-GRPO step's gradient is signal: per-start policy gradients at a checkpoint, and how
well the gradients of different starts agree.

    OMP_NUM_THREADS=2 MUJOCO_GL=egl python scripts/gradient_agreement.py --policy-path checkpoints/tiny_scenes_stop_sft \\
        --starts 64 --out outputs/gradient_agreement --config-json '{"seed": 2000, "num_generations": 8,
        "samples_per_step": 4, "max_completion_length": 128, "temperature": 0.7, "rewards": ["success", "format"],
        "online": {"task": "all", "hold_steps": 5, "max_decisions": 60, "decisions_per_episode": 4,
        "keep_last_decision": true}}'

`--config-json` is the GRPO stage's (`python -m lerobot_mobilevla.rl.stage --mode=episodes`); nothing is trained.
The checkpoint gets the stage's fresh LoRA adapter (or every weight, `"trainable": "all"`), the episodes mode's
`EpisodeWorld` samples N episodes from each of `--starts` starts (start i is episode seed + i of task i mod 6, the
starts a run with that seed trains on), builds the same loss rows, rewards and group advantages as `train_grpo`,
and takes for each start b the gradient of its rows' policy-gradient term,

    g_b = grad_theta  sum_{rows r of b} sum_{tokens t} A_r * log pi_theta(o_{r,t} | q_r, o_{r,<t})

(the clipped ratio is 1 and the KL term's gradient 0 at the checkpoint itself; a step's gradient is the sum of its
starts' g_b over its token count). With the starts independent, g_b = mu + noise_b, and from the Gram matrix
K_bc = g_b . g_c:

    signal  |mu|^2  = mean of K_bc over b != c          (unbiased)
    noise   sigma^2 = mean of K_bb - |mu|^2              (per start, summed over parameters)
    expected cosine of two independent steps of B starts:  c(B) = |mu|^2 / (|mu|^2 + sigma^2 / B)
    starts a step for c = 0.5:                             B_half = sigma^2 / |mu|^2

It also reports the measured cosine between the disjoint B-start steps (B = `samples_per_step`, in start order,
as a run groups them), each step against the sum of all other starts, and a bootstrap over starts (5-95%).
Each signal is also split by tokens: "think" (the reasoning before `<answer>`) and "answer" (from `<answer>` on):
where in the completion the signal lies. Per task, the same estimate between the tasks' mean gradients (mu_t . mu_u and their cosine): whether one
task's gradient works against another's. Signals: "total" (the configured reward weights: what a run trains on)
and each enabled reward alone. Writes `gradient_agreement.json` (the figures, per-start tasks and successes) and
`gram.npz` (the Gram matrices) in `--out`, and `episodes.jsonl` as a run does; `--reanalyse --out DIR`
recomputes the figures from them.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from lerobot_mobilevla.cli import docstring_parser

REPORT_NAME, GRAM_NAME = "gradient_agreement.json", "gram.npz"


def agreement(gram: np.ndarray, batch: int) -> dict[str, float | None]:
    """Signal and noise of per-start gradients from their (G, G) Gram matrix; `batch` starts a step."""
    g = gram.shape[0]
    off = ~np.eye(g, dtype=bool)
    mu2 = float(gram[off].mean())
    sigma2 = float(np.trace(gram) / g - mu2)
    out: dict[str, float | None] = {"signal_mu2": mu2, "noise_sigma2": sigma2,
                                    "signal_share_per_start": mu2 / (mu2 + sigma2) if mu2 + sigma2 > 0 else None}
    for b in sorted({1, 4, 8, 16, 32, 64, batch}):
        out[f"expected_cosine_{b}"] = mu2 / (mu2 + sigma2 / b) if mu2 > 0 else 0.0
    out["starts_for_cosine_half"] = sigma2 / mu2 if mu2 > 0 else None
    steps = [np.arange(i, i + batch) for i in range(0, g - batch + 1, batch)]
    if len(steps) >= 2:
        norms = [np.sqrt(gram[np.ix_(s, s)].sum()) for s in steps]
        pairs = [gram[np.ix_(a, b)].sum() / (norms[i] * norms[j] + 1e-30)
                 for i, a in enumerate(steps) for j, b in enumerate(steps) if i < j]
        out["measured_step_cosine"] = float(np.mean(pairs))
        rest = []
        for s in steps:
            others = np.setdiff1d(np.arange(g), s)
            dot = gram[np.ix_(s, others)].sum()
            rest.append(dot / (np.sqrt(gram[np.ix_(s, s)].sum() * gram[np.ix_(others, others)].sum()) + 1e-30))
        out["measured_step_vs_rest_cosine"] = float(np.mean(rest))
    return out


def task_agreement(gram: np.ndarray, tasks: list[str]) -> dict:
    """Per task t, the mean gradient mu_t of its starts: {"tasks", "starts", "dot": [t][u] the unbiased estimate of
    mu_t . mu_u (pairs of distinct starts), "cosine": [t][u] = dot / sqrt(dot_tt dot_uu), None unless both > 0}."""
    names = sorted(set(tasks))
    index = {t: np.flatnonzero(np.asarray(tasks) == t) for t in names}
    dot = []
    for t in names:
        row = []
        for u in names:
            block = gram[np.ix_(index[t], index[u])]
            row.append(float(block[~np.eye(len(index[t]), dtype=bool)].mean()) if t == u and len(index[t]) > 1
                       else float(block.mean()) if t != u else None)
        dot.append(row)
    cosine = [[float(dot[i][j] / np.sqrt(dot[i][i] * dot[j][j]))
               if dot[i][i] is not None and dot[j][j] is not None and dot[i][i] > 0 and dot[j][j] > 0 else None
               for j in range(len(names))] for i in range(len(names))]
    return {"tasks": names, "starts": [int(len(index[t])) for t in names], "dot": dot, "cosine": cosine}


def bootstrap(gram: np.ndarray, batch: int, draws: int = 1000, seed: int = 0) -> dict[str, list[float]]:
    """5-95% over starts resampled with replacement of the expected step cosine c(batch) and the signal share."""
    rng = np.random.default_rng(seed)
    g = gram.shape[0]
    cos, share = [], []
    for _ in range(draws):
        idx = rng.integers(0, g, g)
        sub = gram[np.ix_(idx, idx)]
        distinct = idx[:, None] != idx[None, :]
        mu2 = sub[distinct].mean()
        m2 = np.diag(sub).mean()
        sigma2 = m2 - mu2
        cos.append(mu2 / (mu2 + sigma2 / batch) if mu2 > 0 else 0.0)
        share.append(mu2 / m2)
    return {f"expected_cosine_{batch}": [float(np.percentile(cos, 5)), float(np.percentile(cos, 95))],
            "signal_share_per_start": [float(np.percentile(share, 5)), float(np.percentile(share, 95))]}


def signal_advantages(per_func: torch.Tensor, signals: dict[str, torch.Tensor], n: int, scale_rewards: str) -> dict[str, torch.Tensor]:
    """(R, K) rewards per function -> {signal: (R,) group advantages of the signal's weighted sum}, as `train_grpo`."""
    from lerobot_mobilevla.rl.grpo import group_advantages, total_rewards

    return {name: group_advantages(total_rewards(per_func, weights), n, scale_rewards)[0] for name, weights in signals.items()}


def start_gradients(model, groups, advantages: dict[str, torch.Tensor], rows_per_start: int, cfg,
                    spans: dict[str, torch.Tensor] | None = None) -> dict[str, list[np.ndarray]]:
    """{signal: [g_b (P,) float32 for each start b of `groups`]}: the gradient over the trainable parameters of
    sum over start b's rows and completion tokens of -A * log pi (the step's loss before its token normalizer).
    With `spans` ({span: (R, C) mask}, a partition of the completion tokens), also "signal:span" over that span's
    tokens only; "signal" is then their sum (the gradient is linear in the tokens)."""
    from lerobot_mobilevla.rl.grpo import (
        _accepts_logits_to_keep,
        grpo_loss,
        token_logps,
    )

    params = [p for p in model.parameters() if p.requires_grad]
    keep_logits = _accepts_logits_to_keep(model)
    input_ids = torch.cat([groups.prompt_ids, groups.completion_ids], dim=1)
    attention = torch.cat([groups.prompt_mask, groups.completion_mask], dim=1)
    width = groups.completion_ids.shape[1]
    masks = spans or {"": groups.completion_mask}
    parts = [(name, span) for name in advantages for span in masks]
    grads: dict[str, list[np.ndarray]] = {name: [] for name in advantages}
    grads.update({f"{name}:{span}": [] for name, span in parts if span})
    for b in range(groups.prompt_ids.shape[0] // rows_per_start):
        rows = slice(b * rows_per_start, (b + 1) * rows_per_start)
        extras = {key: value[rows] for key, value in groups.extras.items()}
        logps = token_logps(model, input_ids[rows], attention[rows], extras, width, cfg.temperature, keep_logits)
        whole = {name: 0.0 for name in advantages}
        for i, (name, span) in enumerate(parts):
            loss, _ = grpo_loss(logps, logps.detach(), None, advantages[name][rows], masks[span][rows],
                                cfg.epsilon, 0.0, cfg.loss_type, normalizer=1.0)
            g = torch.autograd.grad(loss, params, retain_graph=i < len(parts) - 1, allow_unused=True)
            flat = torch.cat([(x if x is not None else torch.zeros_like(p)).reshape(-1) for x, p in zip(g, params)])
            flat = flat.float().cpu().numpy()
            whole[name] = whole[name] + flat
            if span:
                grads[f"{name}:{span}"].append(flat)
        for name in advantages:
            grads[name].append(whole[name])
    return grads


def per_start_gradients(policy, world, rewards, settings, starts: int) -> tuple[dict[str, np.ndarray], list[dict]]:
    """-> ({signal: (G, P) float32 gradients}, per-start records) for `starts` starts of the world's seeds.
    Signals: "total" (the configured reward weights) and each enabled reward alone, each also split into its
    "think" and "answer" tokens ("total:think", "total:answer", ...)."""
    from lerobot_mobilevla.rl.grpo import (
        answer_spans,
        answer_token_id,
        effective_reward_weights,
        score_completions,
    )

    cfg = settings.grpo
    model, tokenizer = policy.model, policy.tokenizer
    answer_id = answer_token_id(tokenizer)
    signals = {"total": effective_reward_weights(cfg, len(rewards))}
    for k, (name, on) in enumerate(zip(settings.reward_names, cfg.reward_switches)):
        if on:
            signals[name] = torch.nn.functional.one_hot(torch.tensor(k), len(rewards)).float()
    n = cfg.num_generations
    rows_per_start = n * world.settings.decisions_per_episode
    grads: dict[str, list[np.ndarray]] = {}
    records: list[dict] = []
    source = world.start_source(cfg.samples_per_step)
    bar = tqdm(total=starts, desc="starts")
    model.train()
    while len(records) < starts:
        groups = world.generate_fn(model, tokenizer, next(source), cfg)
        advantages = signal_advantages(score_completions(rewards, groups), signals, n, cfg.scale_rewards)
        spans = answer_spans(groups.completion_ids, groups.completion_mask, answer_id)
        step = start_gradients(model, groups, advantages, rows_per_start, cfg, spans)
        for b in range(min(len(step["total"]), starts - len(records))):
            for name in step:
                grads.setdefault(name, []).append(step[name][b])
            rows = slice(b * rows_per_start, (b + 1) * rows_per_start)
            start = groups.reward_columns["start"][rows.start]
            success = groups.reward_columns["success"][rows][:n]  # draw 0's N rows: the N episodes
            records.append({"task": start.task, "seed": start.seed, "successes": int(sum(success)),
                            "tokens": int(groups.completion_mask[rows].sum())})
            bar.update(1)
    bar.close()
    return {name: np.stack(v) for name, v in grads.items()}, records


def main(argv: list[str] | None = None) -> None:
    parser = docstring_parser(__doc__)
    parser.add_argument("--policy-path", help="the checkpoint (a pretrained_model directory)")
    parser.add_argument("--config-json", default="{}", help="the GRPO stage's config (episodes mode) as JSON")
    parser.add_argument("--starts", type=int, default=64, help="starts to sample (N episodes each); >= 2 steps' worth")
    parser.add_argument("--out", required=True, help="output directory")
    parser.add_argument("--reanalyse", action="store_true",
                        help="sample nothing: recompute the figures of --out from its saved Gram matrices")
    args = parser.parse_args(argv)
    out = Path(args.out)
    if args.reanalyse:
        for name in (REPORT_NAME, GRAM_NAME):
            if not (out / name).is_file():
                raise SystemExit(f"--reanalyse: {out / name} not found (run without --reanalyse first)")
        write_report(out)
        return
    if args.policy_path is None:
        raise SystemExit("--policy-path is required (unless --reanalyse)")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from lerobot_mobilevla.rl.episodes import EpisodeSettings, EpisodeWorld
    from lerobot_mobilevla.rl.policy_bridge import bound_rewards, load_for_grpo
    from lerobot_mobilevla.rl.stage import adapter_settings, parse_stage_config, reward_functions_for

    try:
        settings = parse_stage_config(json.loads(args.config_json), "episodes")
    except (ValueError, json.JSONDecodeError) as exc:
        raise SystemExit(f"--config-json: {exc}") from exc
    if args.starts < 2 * settings.grpo.samples_per_step:
        raise SystemExit(f"--starts={args.starts}: expected at least two steps' worth (2 x samples_per_step = "
                         f"{2 * settings.grpo.samples_per_step})")
    out.mkdir(parents=True, exist_ok=True)
    (out / "episodes.jsonl").unlink(missing_ok=True)
    t0 = time.perf_counter()
    torch.manual_seed(settings.grpo.seed)
    policy, pre, _ = load_for_grpo(args.policy_path, adapter_settings(settings), settings.device, trainable=settings.trainable)
    world = EpisodeWorld(policy, pre, EpisodeSettings(**{"seed": settings.grpo.seed, **settings.online}),
                         log_path=out / "episodes.jsonl")
    rewards = bound_rewards(reward_functions_for("episodes"), settings.reward_names, policy)
    grads, records = per_start_gradients(policy, world, rewards, settings, args.starts)
    world.close()
    report = {"policy": args.policy_path, "config": json.loads(args.config_json), "starts": len(records),
              "parameters": int(next(iter(grads.values())).shape[1]), "samples_per_step": settings.grpo.samples_per_step,
              "successes": sum(r["successes"] for r in records), "episodes": len(records) * settings.grpo.num_generations,
              "groups_without_success_spread": sum(r["successes"] in (0, settings.grpo.num_generations) for r in records),
              "per_start": records, "wall_s": time.perf_counter() - t0}
    grams = {name: g.astype(np.float64) @ g.astype(np.float64).T for name, g in grads.items()}
    np.savez(out / GRAM_NAME, **grams)
    (out / REPORT_NAME).write_text(json.dumps(report, indent=2))
    write_report(out)


def write_report(out: Path) -> dict:
    """Adds the figures of every signal (`agreement`, `bootstrap`, `task_agreement`) to `out`'s report from its
    saved Gram matrices; prints a line per signal. -> the report."""
    report = json.loads((out / REPORT_NAME).read_text())
    batch, tasks = report["samples_per_step"], [r["task"] for r in report["per_start"]]
    with np.load(out / GRAM_NAME) as saved:
        grams = {name: saved[name] for name in saved.files if saved[name].ndim == 2}
    report["signals"] = {name: {**agreement(gram, batch), "bootstrap_5_95": bootstrap(gram, batch),
                                "tasks": task_agreement(gram, tasks)} for name, gram in grams.items()}
    (out / REPORT_NAME).write_text(json.dumps(report, indent=2))
    for name, s in report["signals"].items():
        half = s["starts_for_cosine_half"]
        print(f"{name}: signal share per start {s['signal_share_per_start']}; expected cosine of two {batch}-start "
              f"steps {s[f'expected_cosine_{batch}']:.3f} (measured {s.get('measured_step_cosine', float('nan')):.3f}); "
              f"starts a step for cosine 0.5: {'none (no signal measured)' if half is None else round(half)}")
    print(f"{report['successes']} successes in {report['episodes']} episodes; {report['wall_s']:.0f} s; {out}")
    return report

if __name__ == "__main__":
    main()
