"""Where does a mobilevla_r1 checkpoint stop? Its stop rate on expert frames, by how far the goal is.

    python research/stop_hazard.py --policy-path checkpoints/tiny_scenes_stop_sft --dataset-root <held-out data> \\
        --repo-id <id> [--frames 512] [--samples 4] [--temperature 0.7] [--still-history] [--json out.json]

For each of `--frames` random frames (held-out episodes: generate some with `--seed 10000`), `--samples`
decisions decoded as `lerobot-eval` decodes them (sampled at `--temperature`; 0 is greedy, one sample), each
parsed by the CoT contract. Printed per band of the expert's goal distance (`expert.goal[0]`, m): the frames,
the share the expert labels stop, the share of the policy's decisions that stop, and of those the share that
were a failed parse (the contract's safe stop). In closed loop a decision is held for `n_action_steps` control
steps, so a policy that stops in a share p of its decisions where the expert walks on, over the k decisions an
episode spends in that band, ends the episode short with chance 1 - (1 - p)^k: a rate of a few percent far from
the goal is what failed stops 2 m short look like on expert frames. Beyond 1.5 m the frames are also split by
whether the goal point lies within the camera's half view (45 degrees). `--still-history` (a policy that reads past RGB
frames) puts the current frame in every past slot: the view of a body that has stood still, as the expert does
only at its stop, while a policy in closed loop also stands (turning in place, or holding a slow command).
"""

from __future__ import annotations

import json
import math

import numpy as np
import torch
from observation_reliance import HALF_VIEW_DEG, frame_probe_parser, policy_and_frames

#: the bands' upper edges, m (the last is open): Go to's expert stops at 0.8 m, the gate tasks' past the opening
BAND_EDGES_M = (0.5, 1.0, 1.5, 2.5, math.inf)
#: beyond this distance (m) the frames are also split by whether the goal point is within the camera's half view
FAR_M = 1.5


def bands() -> list[tuple[float, float, str]]:
    """(lower m, upper m, label) of each band in distance order, e.g. (1.0, 1.5, "1-1.5 m"), (2.5, inf, ">= 2.5 m")."""
    lowers = (0.0, *BAND_EDGES_M[:-1])
    return [(lo, hi, f">= {lo:g} m" if math.isinf(hi) else f"{lo:g}-{hi:g} m") for lo, hi in zip(lowers, BAND_EDGES_M, strict=True)]


def stop_rates(distances_m: np.ndarray, expert_stop: np.ndarray, policy_stop: np.ndarray, failed_parse: np.ndarray) -> dict:
    """Per band: `distances_m` (N,), `expert_stop` (N,) bool, `policy_stop` / `failed_parse` (N, S) bool ->
    {band: {frames, expert_stop, policy_stop, failed_parse_of_stops}}, bands in distance order."""
    rows = {}
    for lower, upper, label in bands():
        rows_in = (distances_m >= lower) & (distances_m < upper)
        if not rows_in.any():
            continue
        stops = int(policy_stop[rows_in].sum())
        rows[label] = {"frames": int(rows_in.sum()), "expert_stop": float(expert_stop[rows_in].mean()),
                       "policy_stop": float(policy_stop[rows_in].mean()),
                       "failed_parse_of_stops": float(failed_parse[rows_in].sum() / stops) if stops else float("nan")}
    return rows


def far_stop_rates_by_view(distances_m: np.ndarray, bearings_rad: np.ndarray, policy_stop: np.ndarray) -> dict:
    """The frames beyond `FAR_M`, split by |goal bearing| < `HALF_VIEW_DEG` (the goal point in view) or not ->
    {"in view" / "out of view": {frames, policy_stop}} (`policy_stop` (N, S) bool); a side without frames is left out."""
    far = distances_m >= FAR_M
    in_view = np.abs(np.degrees(bearings_rad)) < HALF_VIEW_DEG
    return {label: {"frames": int(rows.sum()), "policy_stop": float(policy_stop[rows].mean())}
            for label, rows in (("in view", far & in_view), ("out of view", far & ~in_view)) if rows.any()}


def still_history(rgb: torch.Tensor) -> torch.Tensor:
    """(B, T, C, H, W) RGB history -> the same shape with the newest frame in every slot (a body that stood still)."""
    if rgb.dim() != 5:
        raise SystemExit(f"--still-history: the checkpoint reads one RGB frame {tuple(rgb.shape)}, no history to still")
    return rgb[:, -1:].expand_as(rgb).contiguous()


def main(argv: list[str] | None = None) -> None:
    p = frame_probe_parser(__doc__, 512, "picks the frames and seeds the sampling")
    p.add_argument("--samples", type=int, default=4, help="sampled decisions a frame (1 when greedy)")
    p.add_argument("--temperature", type=float, default=0.7, help="decoding temperature; 0: greedy")
    p.add_argument("--still-history", action="store_true", help="the current RGB frame in every past slot (a body at rest)")
    args = p.parse_args(argv)
    if args.samples < 1 or not args.temperature >= 0:
        raise SystemExit(f"--samples must be >= 1 and --temperature >= 0, got {args.samples} and {args.temperature}")
    from lerobot.utils.collate import lerobot_collate_fn
    from tqdm import tqdm

    from lerobot_mobilevla import cot

    policy, pre, frames = policy_and_frames(args.policy_path, args.dataset_root, args.repo_id, args.frames, args.seed)
    if "expert.goal" not in frames[0]:
        raise SystemExit(f"--dataset-root={args.dataset_root}: no expert.goal column (our sim generator writes it)")
    actions = policy.config.actions
    stop_id = list(actions).index("stop")
    goals = np.stack([np.asarray(f["expert.goal"], dtype=np.float64) for f in frames])  # (N, 2) [m, rad]
    distances = goals[:, 0]
    expert_stop = np.array([int(round(float(f["action"][3]))) == stop_id for f in frames])
    greedy = args.temperature == 0
    samples = 1 if greedy else args.samples
    decoding = {"do_sample": False} if greedy else {"do_sample": True, "temperature": args.temperature}
    torch.manual_seed(args.seed)
    policy_stop = np.zeros((len(frames), samples), dtype=bool)
    failed_parse = np.zeros_like(policy_stop)
    for start in tqdm(range(0, len(frames), args.batch_size), desc="decisions", unit="batch"):
        batch = lerobot_collate_fn(frames[start:start + args.batch_size])
        if args.still_history:
            rgb_key = policy.config.resolved_rgb_key
            batch[rgb_key] = still_history(batch[rgb_key])
        batch = pre(batch)
        for s in range(samples):
            for i, text in enumerate(policy.generate_completions(batch, **decoding)):
                parsed = cot.parse_completion(text, actions, policy.config.limits)
                policy_stop[start + i, s] = parsed.action == "stop"
                failed_parse[start + i, s] = not parsed.ok
    rows = stop_rates(distances, expert_stop, policy_stop, failed_parse)
    by_view = far_stop_rates_by_view(distances, goals[:, 1], policy_stop)

    print(f"\n{len(frames)} frames of {args.dataset_root}{' (history stilled)' if args.still_history else ''}, "
          f"{samples} decision(s) each at T {args.temperature:g}; checkpoint {args.policy_path}")
    print("| goal distance | frames | expert stops | policy stops | failed parses of its stops |\n|---|---|---|---|---|")
    for label, row in rows.items():
        print(f"| {label} | {row['frames']} | {row['expert_stop']:.3f} | {row['policy_stop']:.3f} | "
              f"{row['failed_parse_of_stops']:.2f} |")
    print(f"\nbeyond {FAR_M:g} m, by the goal point's bearing (in view: |bearing| < {HALF_VIEW_DEG:g} deg):")
    for label, row in by_view.items():
        print(f"| {label} | {row['frames']} | policy stops {row['policy_stop']:.3f} |")
    if args.json is not None:
        args.json.write_text(json.dumps({"frames": len(frames), "samples": samples, "temperature": args.temperature,
                                         "still_history": args.still_history, "bands": rows, "far_by_view": by_view},
                                        indent=2))


if __name__ == "__main__":
    main()
