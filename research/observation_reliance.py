"""Does a mobilevla_r1 checkpoint act on what it sees? Its commands on dataset frames, with real and shuffled observations.

    python research/observation_reliance.py --policy-path outputs/tiny_results/sft/step/checkpoints/last/pretrained_model \\
        --dataset-root outputs/tiny_results/data --repo-id local/tiny_results_sim [--frames 128] [--seed 0] [--json out.json]

Picks `--frames` random frames of the dataset (held-out episodes: generate some with `--seed 10000`), runs the
policy's greedy decision on each (the command parsed from its own reasoning, as in `lerobot-eval`) and
compares it with the frame's `action`, first with the frames' own observations, then with the
observations (RGB, depth, points, state) permuted across the frames, the instructions kept. Printed per
row: the share of decisions in the CoT contract's exact format and the share that parse at all (a new preset's
first check), the target-text cross-entropy (when the dataset has CoT rows), the mean |error| of vx, vy (m/s) and
wz (rad/s), the action-label accuracy, and how often the sign of wz agrees with the dataset's where
|wz| > 0.2 rad/s; a last row gives the velocity error of the constant dataset-mean command. A command
that depends on the observations is better with the real ones than with shuffled ones, and better than
the constant; a policy that steers by the instruction alone is not. With a goal head
(`--policy.goal_loss_weight`) and an `expert.goal` column, the head's MSE is printed too. With that column, two
side readings of the goals in view more than 10 degrees off the heading (|bearing| 10-45 deg): how often the
goal head's bearing, and the bearing the reasoning states ("12 degrees to my left"; "straight ahead" counts as
no side), and the answer's turn (wz; none: no side) fall on the goal's side, beside the expert's own turns: where the
policy's side reading is lost, in its state, its reasoning or its answer; and the same three for the goals out of
view, 45-150 degrees off (the way back to a target the frames no longer show).
"""

from __future__ import annotations

import json
import os
import random
from pathlib import Path

import numpy as np
import torch

from lerobot_mobilevla.cli import docstring_parser
from lerobot_mobilevla.envs.camera import CameraSpec

TURNING_WZ = 0.2  # rad/s: frames turning at least this fast count for the wz sign agreement
#: half the horizontal view of our generator's camera (square frames: the vertical `fovy_deg`), deg
HALF_VIEW_DEG = CameraSpec().fovy_deg / 2
SIDED_DEG = (10.0, HALF_VIEW_DEG)  # |goal bearing| band (deg) of the frames whose goal has a side and is in view
OUT_OF_VIEW_DEG = (HALF_VIEW_DEG, 150.0)  # |goal bearing| band (deg) of the frames whose goal is out of view, to one side


def side_agreement(predicted_deg: np.ndarray, truth_deg: np.ndarray, band: tuple[float, float] = SIDED_DEG) -> float:
    """Share of the frames with |truth| in `band` (deg) whose prediction (deg or rad/s, left +; nan: none stated) has
    the truth's sign; nan when no frame is in the band."""
    sided = (np.abs(truth_deg) > band[0]) & (np.abs(truth_deg) < band[1])
    if not sided.any():
        return float("nan")
    return float((np.sign(np.nan_to_num(predicted_deg[sided])) == np.sign(truth_deg[sided])).mean())


def command_errors(commands: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    """`commands`, `truth` (N, 4) [vx, vy, wz, action_id] -> mean |error| per velocity, label accuracy, wz sign agreement."""
    err = np.abs(commands[:, :3] - truth[:, :3]).mean(axis=0)
    turning = np.abs(truth[:, 2]) > TURNING_WZ
    sign = float((np.sign(commands[turning, 2]) == np.sign(truth[turning, 2])).mean()) if turning.any() else float("nan")
    return {"vx_err": float(err[0]), "vy_err": float(err[1]), "wz_err": float(err[2]),
            "action_acc": float((np.round(commands[:, 3]) == truth[:, 3]).mean()), "wz_sign_agreement": sign}


def policy_and_frames(policy_path: Path, dataset_root: Path, repo_id: str, count: int, seed: int) -> tuple:
    """The checkpoint at `policy_path` in eval mode (its CoT and goal targets read from the dataset) with its
    preprocessor, and `count` random frames of the dataset (all when it has fewer; picked by `seed`), each with
    the policy's own frame history -> (policy, preprocessor, frames). Refuses a path that is no checkpoint or
    no LeRobotDataset, naming the flag."""
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
    from tqdm import tqdm

    from lerobot_mobilevla.data.cot_targets import CoTTargets
    from lerobot_mobilevla.data.frame_column import FrameColumn
    from lerobot_mobilevla.rl.policy_bridge import load_checkpoint_for_cli

    policy, pre, _ = load_checkpoint_for_cli(policy_path)
    if not (dataset_root / "meta" / "info.json").is_file():
        raise SystemExit(f"--dataset-root={dataset_root}: not a LeRobotDataset (no meta/info.json)")
    meta = LeRobotDatasetMetadata(repo_id, root=dataset_root)
    dataset = LeRobotDataset(repo_id, root=dataset_root, delta_timestamps=resolve_delta_timestamps(policy.config, meta))
    policy.cot_targets = CoTTargets.from_dataset_meta(meta, policy.config.recipe)
    if policy.goal_head is not None:
        policy.goal_targets = FrameColumn.from_dataset_meta(meta, policy.config.goal_key)
    picked = random.Random(seed).sample(range(len(dataset)), min(count, len(dataset)))
    return policy, pre, [dataset[i] for i in tqdm(picked, desc="frames", unit="frame")]


def frame_probe_parser(doc: str, frames: int, seed_help: str):
    """The flags of a probe on a checkpoint's decisions on dataset frames (`policy_and_frames`'s, the batch size,
    the JSON output), with the script's `doc` as its help and `frames` frames by default."""
    p = docstring_parser(doc)
    p.add_argument("--policy-path", type=Path, required=True, help="a mobilevla_r1 pretrained_model directory")
    p.add_argument("--dataset-root", type=Path, required=True, help="a LeRobotDataset root with RGB (and depth / points)")
    p.add_argument("--repo-id", required=True, help="its repo id")
    p.add_argument("--frames", type=int, default=frames, help="random frames to decide on")
    p.add_argument("--batch-size", type=int, default=32, help="frames per generation batch")
    p.add_argument("--seed", type=int, default=0, help=seed_help)
    p.add_argument("--json", type=Path, default=None, help="also write the figures here")
    return p


def main(argv: list[str] | None = None) -> None:
    args = frame_probe_parser(__doc__, 128, "picks the frames and the permutation").parse_args(argv)
    from lerobot.utils.collate import lerobot_collate_fn
    from tqdm import tqdm

    from lerobot_mobilevla import cot
    from lerobot_mobilevla.envs.cot_text import stated_goal

    policy, pre, frames = policy_and_frames(args.policy_path, args.dataset_root, args.repo_id, args.frames, args.seed)
    n = len(frames)
    truth = torch.stack([f["action"] for f in frames]).float().numpy()
    goal_bearing_deg = np.degrees([float(f["expert.goal"][1]) for f in frames]) if "expert.goal" in frames[0] else None
    head_out: list[torch.Tensor] = []
    if policy.goal_head is not None:
        policy.goal_head.register_forward_hook(lambda _m, _i, out: head_out.append(out.detach().float()))
    real = pre(lerobot_collate_fn(frames))
    permutation = torch.randperm(n, generator=torch.Generator().manual_seed(args.seed + 1))
    shuffled = {k: (v[permutation] if k.startswith("observation.") and isinstance(v, torch.Tensor) else v) for k, v in real.items()}

    def rows_of(batch: dict, start: int, stop: int) -> dict:
        return {k: (v[start:stop] if isinstance(v, torch.Tensor | list) else v) for k, v in batch.items()}

    figures = {}
    for name, batch in (("real observations", real), ("shuffled observations", shuffled)):
        texts = []
        for start in tqdm(range(0, n, args.batch_size), desc=name, unit="batch"):
            texts += policy.generate_completions(rows_of(batch, start, start + args.batch_size))
        parsed = [cot.parse_completion(t, policy.config.actions, policy.config.limits) for t in texts]
        commands = np.stack([p.as_vector() for p in parsed])
        row = command_errors(commands, truth)
        row["exact_format"] = float(np.mean([p.exact_format for p in parsed]))  # the CoT contract's template, exactly
        row["parsed_ok"] = float(np.mean([p.ok for p in parsed]))  # a command read at all (else the safe stop)
        head_out.clear()
        with torch.no_grad():
            _, logs = policy.forward(batch)
        row["ce_loss"] = logs.get("ce_loss", logs["loss"]) if policy.cot_targets is not None else float("nan")
        if "goal_loss" in logs:
            row["goal_mse"] = logs["goal_loss"]
        if goal_bearing_deg is not None:
            stated = np.array([(g[1] if (g := stated_goal(t)) is not None else np.nan) for t in texts])
            row["stated_side_acc"] = side_agreement(stated, goal_bearing_deg)
            row["stated_side_acc_out_of_view"] = side_agreement(stated, goal_bearing_deg, OUT_OF_VIEW_DEG)
            row["turn_side_acc"] = side_agreement(commands[:, 2], goal_bearing_deg)  # the answer's wz (rad/s, left +)
            row["turn_side_acc_out_of_view"] = side_agreement(commands[:, 2], goal_bearing_deg, OUT_OF_VIEW_DEG)
            if head_out:  # the head's [distance / 5 m, sin, cos] on the prompt state
                head = head_out[-1].numpy()
                head_deg = np.degrees(np.arctan2(head[:, 1], head[:, 2]))
                row["goal_head_side_acc"] = side_agreement(head_deg, goal_bearing_deg)
                row["goal_head_side_acc_out_of_view"] = side_agreement(head_deg, goal_bearing_deg, OUT_OF_VIEW_DEG)
        figures[name] = row
    constant = np.tile(truth.mean(axis=0), (n, 1))
    figures["constant (dataset mean)"] = {k: v for k, v in command_errors(constant, truth).items() if k.endswith("_err")}
    if goal_bearing_deg is not None:
        figures["expert (the frames' own commands)"] = {
            "turn_side_acc": side_agreement(truth[:, 2], goal_bearing_deg),
            "turn_side_acc_out_of_view": side_agreement(truth[:, 2], goal_bearing_deg, OUT_OF_VIEW_DEG)}

    print(f"\n{n} frames of {args.dataset_root}; checkpoint {args.policy_path}")
    columns = ["exact_format", "parsed_ok", "ce_loss", "vx_err", "vy_err", "wz_err", "action_acc", "wz_sign_agreement", "goal_mse", "goal_head_side_acc",
               "stated_side_acc", "turn_side_acc", "goal_head_side_acc_out_of_view", "stated_side_acc_out_of_view",
               "turn_side_acc_out_of_view"]
    print("| inputs | " + " | ".join(columns) + " |\n|---|" + "---|" * len(columns))
    for name, row in figures.items():
        print(f"| {name} | " + " | ".join("-" if c not in row else f"{row[c]:.3f}" for c in columns) + " |")
    if args.json is not None:
        args.json.write_text(json.dumps({"frames": n, "figures": figures}, indent=2))


if __name__ == "__main__":
    main()
