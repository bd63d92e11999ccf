"""Can an RGB tower see what the task needs? Linear and small-MLP probes on its frozen features of expert frames.

    python scripts/perception_probe.py [--tasks all] [--episodes 12] [--frame-stride 2] [--sizes 64 96 128] \\
        [--towers siglip-random effnet-random effnet-imagenet] [--policy-path CKPT] [--tokens-per-image 4] \\
        [--condition-on-target] [--perturb-rate 0.03 --perturb-max-wz 1.5] [--history-frames 1 3] [--history-strides 10] [--json out.json]

Renders the scripted expert's episodes of our MuJoCo world (QUARD tasks, `--render-size` pixels; episode
seeds 0 .. episodes-1 per task, every `--frame-stride`-th frame; with `--perturb-rate` the executed turn rate
perturbed as the dataset generator's option does, so that targets leave the view and the expert turns back) and
labels each frame with the goal's
distance (m) and bearing (rad, left +) from the body and whether the instructed object (its landmark, the
goal point where it has none) lies in the camera's field of view (`MobileVLAEnv.target_in_view`). Each
tower (`build_rgb_tower` of the tiny network with `vision_tower_type`, `image_size` and, for SigLIP, its
`vision.image_size` set; random init seeded with `--seed`) encodes the frames resized to each `--sizes`
side into the `tokens_per_image` tokens the LLM would see, flattened; `--policy-path` adds a checkpoint's own
(trained) RGB tower at its own size and tokens ("policy"). With `--history-frames k` a frame's features are those
of it and of its k-1 predecessors a `--history-strides` stride of steps apart (clamped to the episode's first frame,
as LeRobot pads), concatenated: what the policy's frame memory shows. Probes, fitted on the first half of
each task's episodes, tuned on the next quarter, scored on the last quarter (held-out episodes):
- ridge: ridge regression of [distance, sin bearing, cos bearing, in view (0/1)] (solved in the dual),
  its penalty picked per target on the tuning episodes;
- mlp: one hidden layer (ReLU), Adam, the same targets (the in-view one through a logistic loss), the
  epoch with the best tuning loss kept.
With `--condition-on-target` each probe also reads the words of the instructed object's phrase, one column a
word ("the blue cylinder": blue, cylinder; none for a goal point), what the LLM has from the text: a scene with
distractors shows several objects, and only the instruction says which is the goal. The MLP can bind the phrase
to a place in the features; ridge, linear in both, cannot (a floor for the binding).
Printed (and written as JSON with `--json`): distance MAE (m), bearing MAE (deg, wrapped; over all test frames
and over those with the target in view, the ones whose image can show it), the side (left or right) read right
for the goals in view more than `SIDE_DEG` off the heading (what a turn needs), the side read right for the
targets out of view but less than `BEHIND_DEG` off (the way back: only the history can show it), in-view balanced
accuracy, per tower / size / memory / probe, beside the constant predictor (training mean / majority).
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from lerobot_mobilevla.cli import docstring_parser

TOWERS = ("siglip-random", "effnet-random", "effnet-imagenet")
SIDE_DEG = 10.0  # a goal in view at least this far off the heading has a side (left / right) to read
BEHIND_DEG = 150.0  # a target out of view less than this far off the heading has a side to turn back to
RIDGE_PENALTIES = (1e-1, 1.0, 10.0, 100.0, 1e3, 1e4, 1e5)  # times the number of training frames


@dataclass
class Frames:
    """Expert frames: rgb (N, 3, S, S) uint8, distance (N,) m, bearing (N,) rad, in_view (N,) bool,
    split (N,) 0 = fit, 1 = tune, 2 = test, task (N,) task index, target (N,) the instructed object's phrase,
    index (N,) each frame's index into `rgb` (which holds every rendered frame, M of them), first (N,) the index of
    its episode's first frame there, rgb_in_view (M,) bool the target in view in each rendered frame."""

    rgb: np.ndarray
    index: np.ndarray
    first: np.ndarray
    rgb_in_view: np.ndarray
    distance: np.ndarray
    bearing: np.ndarray
    in_view: np.ndarray
    split: np.ndarray
    task: np.ndarray
    target: np.ndarray


def episode_split(k: int, episodes: int) -> int:
    """Episode k of a task's `episodes` -> 0 (fit: the first half), 1 (tune: the next quarter), 2 (test: the rest)."""
    return 0 if k < max(1, episodes // 2) else 1 if k < max(2, (3 * episodes) // 4) else 2


def expert_frames(tasks: list[str], episodes: int, frame_stride: int, render_size: int, perturbation=None) -> Frames:
    """Every `frame_stride`-th frame the expert acts on, with its labels (every frame's RGB kept, for the memory),
    for seeds 0 .. episodes-1 of each task; `perturbation`: a `TurnPerturbation` of the executed turn rate (the
    labels stay the expert's)."""
    from lerobot_mobilevla.envs.expert import ScriptedExpert
    from lerobot_mobilevla.envs.gym_env import MobileVLAEnv
    from lerobot_mobilevla.envs.rollout import turn_perturber

    if episodes < 3:
        raise SystemExit(f"--episodes {episodes}: needs at least 3 per task (fit, tune and test episodes)")
    rgb: list[np.ndarray] = []
    seen: list[bool] = []
    rows: dict[str, list] = {name: [] for name in Frames.__dataclass_fields__ if name not in ("rgb", "rgb_in_view")}
    for t, task in enumerate(tasks):
        env = MobileVLAEnv(suite="vln" if task == "vln" else "quard", task=task, image_size=render_size)
        for k in range(episodes):
            obs, _ = env.reset(seed=k)
            expert, execute, first = ScriptedExpert(env.episode, env.world), turn_perturber(perturbation, k), len(rgb)
            for step in range(10**6):
                rgb.append(obs["pixels"]["rgb"].transpose(2, 0, 1))
                seen.append(env.target_in_view())
                if step % frame_stride == 0:
                    for name, value in (("index", len(rgb) - 1), ("first", first), ("distance", env.goal_distance()),
                                        ("bearing", math.radians(env.goal_bearing_deg())), ("in_view", seen[-1]),
                                        ("split", episode_split(k, episodes)), ("task", t),
                                        ("target", env.episode.target_phrase)):
                        rows[name].append(value)
                obs, _, terminated, truncated, _ = env.step(execute(expert.act()))
                if terminated or truncated:
                    break
        env.close()
    return Frames(rgb=np.stack(rgb), rgb_in_view=np.asarray(seen), **{name: np.asarray(values) for name, values in rows.items()})


def memory_indices(frames: Frames, count: int, stride: int) -> np.ndarray:
    """(N, count) indices into `frames.rgb` of each frame's memory: itself, then `count - 1` older frames `stride`
    steps apart, clamped to its episode's first frame (LeRobot's padding)."""
    return np.maximum(frames.first[:, None], frames.index[:, None] - stride * np.arange(count))


def build_tower(name: str, size: int, tokens_per_image: int, seed: int) -> nn.Module:
    """The RGB tower `name` (TOWERS) of the tiny network at input side `size`, in eval mode."""
    from lerobot_mobilevla.model.config import MobileVLAModelConfig, merge_network_overrides, tiny
    from lerobot_mobilevla.model.encoders import build_rgb_tower

    if name not in TOWERS:
        raise SystemExit(f"--towers: unknown {name!r}; expected some of {', '.join(TOWERS)}")
    overrides: dict = {"image_size": size, "tokens_per_image": tokens_per_image}
    if name == "siglip-random":
        overrides["vision"] = {"image_size": size}
    else:
        overrides |= {"vision_tower_type": "efficientnet_lite0", "efficientnet": {"weights": name.removeprefix("effnet-")}}
    torch.manual_seed(seed)
    return build_rgb_tower(MobileVLAModelConfig.from_dict(merge_network_overrides(tiny().to_dict(), overrides))).eval()


def policy_tower(policy_path: Path) -> tuple[nn.Module, int]:
    """The RGB tower of the mobilevla_r1 checkpoint at `policy_path`, in eval mode, and its input side (px)."""
    from lerobot_mobilevla.rl.policy_bridge import load_checkpoint_for_cli

    policy, _, _ = load_checkpoint_for_cli(policy_path)
    return policy.model.vision_tower, policy.model.config.image_size


@torch.no_grad()
def tower_features(tower: nn.Module, rgb: np.ndarray, batch: int = 64) -> np.ndarray:
    """(N, 3, S, S) uint8 -> (N, tokens_per_image * C) float32: one frame each (the tower resizes it), the tokens flattened."""
    out = [tower(torch.from_numpy(rgb[i:i + batch]).float().div(255).unsqueeze(1)).flatten(1) for i in range(0, len(rgb), batch)]
    return torch.cat(out).numpy()


def target_words(frames: Frames) -> np.ndarray:
    """(N, K) float32: one column per word of the frames' instructed phrases but "the" (sorted; a colour and a
    shape each, shared by every phrase that has them), 1 where the frame's phrase has it."""
    words = [set(phrase.lower().split()) - {"the"} for phrase in frames.target.tolist()]
    vocabulary = sorted(set().union(*words))
    return np.array([[w in frame_words for w in vocabulary] for frame_words in words], dtype=np.float32).reshape(len(words), -1)


def targets(frames: Frames) -> np.ndarray:
    """(N, 4): distance (m), sin and cos of the bearing, in view (0/1)."""
    return np.stack([frames.distance, np.sin(frames.bearing), np.cos(frames.bearing), frames.in_view.astype(float)], 1)


def scores(pred: np.ndarray, frames: Frames, mask: np.ndarray) -> dict[str, float]:
    """Predictions (N, 4) as `targets` (the last column a score, in view when > 0.5) -> the errors on `mask`."""
    predicted = np.arctan2(pred[mask, 1], pred[mask, 2])
    bearing_err = np.abs(np.angle(np.exp(1j * (predicted - frames.bearing[mask]))))
    seen, truth = pred[mask, 3] > 0.5, frames.in_view[mask]
    sided = truth & (np.abs(frames.bearing[mask]) > math.radians(SIDE_DEG))
    behind = ~truth & (np.abs(frames.bearing[mask]) < math.radians(BEHIND_DEG))
    recalls = [float((seen[truth == c] == c).mean()) for c in (True, False) if (truth == c).any()]
    return {"distance_mae_m": float(np.abs(pred[mask, 0] - frames.distance[mask]).mean()),
            "bearing_mae_deg": float(np.degrees(bearing_err).mean()),
            "bearing_in_view_mae_deg": float(np.degrees(bearing_err[truth]).mean()) if truth.any() else float("nan"),
            "side_in_view_acc": float((np.sign(predicted[sided]) == np.sign(frames.bearing[mask][sided])).mean())
            if sided.any() else float("nan"),
            "side_out_of_view_acc": float((np.sign(predicted[behind]) == np.sign(frames.bearing[mask][behind])).mean())
            if behind.any() else float("nan"),
            "in_view_balanced_acc": float(np.mean(recalls))}


def constant_prediction(frames: Frames) -> np.ndarray:
    """The training frames' mean distance, mean bearing direction and majority in-view, for every frame."""
    y = targets(frames)[frames.split == 0]
    row = np.array([y[:, 0].mean(), y[:, 1].mean(), y[:, 2].mean(), float(y[:, 3].mean() > 0.5)])
    return np.tile(row, (len(frames.distance), 1))


def standardise(x: np.ndarray, fit: np.ndarray) -> np.ndarray:
    """Features centred and scaled by the fitting frames' statistics; a feature (nearly) constant there is scaled
    by a hundredth of the mean spread instead, and every value clipped to +-10 (ReLU6 channels dead on the
    fitting frames but alive on others would otherwise blow up)."""
    mean, std = x[fit].mean(0), x[fit].std(0)
    return np.clip((x - mean) / np.maximum(std, 1e-2 * std.mean() + 1e-8), -10, 10)


def ridge_prediction(x: np.ndarray, frames: Frames) -> np.ndarray:
    """Ridge regression per target (float64, in the dual: an (n, n) solve for n fitting frames, whatever the
    feature width; the intercept, the fitting frames' mean, unpenalised), the penalty of each target picked by
    its error on the tuning frames."""
    fit, tune = frames.split == 0, frames.split == 1
    y = targets(frames)
    mean, n = y[fit].mean(0), int(fit.sum())
    xs = torch.from_numpy(standardise(x, fit)).double()
    kernel = xs @ xs[fit].T  # (N, n)
    centred = torch.from_numpy(y[fit] - mean).double()
    best, best_err = None, np.full(y.shape[1], np.inf)
    for penalty in RIDGE_PENALTIES:
        alpha = torch.linalg.solve(kernel[fit] + penalty * n * torch.eye(n, dtype=torch.float64), centred)
        pred = (kernel @ alpha).numpy() + mean
        err = np.abs(pred[tune] - y[tune]).mean(0)
        better = err < best_err
        best = pred if best is None else np.where(better[None], pred, best)
        best_err = np.minimum(err, best_err)
    return best


def mlp_prediction(x: np.ndarray, frames: Frames, hidden: int, epochs: int, seed: int) -> np.ndarray:
    """One-hidden-layer MLP on all four targets (distance standardised, in view through BCE), Adam, minibatches
    of 128; the weights of the epoch with the lowest tuning loss are kept."""
    fit, tune = frames.split == 0, frames.split == 1
    y = targets(frames)
    d_mean, d_std = y[fit, 0].mean(), y[fit, 0].std() + 1e-6
    xs = torch.from_numpy(standardise(x, fit)).float()
    ys = torch.from_numpy(np.column_stack([(y[:, 0] - d_mean) / d_std, y[:, 1:]])).float()
    torch.manual_seed(seed)
    net = nn.Sequential(nn.Dropout(0.2), nn.Linear(xs.shape[1], hidden), nn.ReLU(), nn.Linear(hidden, 4))
    opt = torch.optim.Adam(net.parameters(), lr=1e-3, weight_decay=1e-4)

    def loss(out: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        return nn.functional.mse_loss(out[:, :3], target[:, :3]) + nn.functional.binary_cross_entropy_with_logits(out[:, 3], target[:, 3])

    fit_idx = torch.from_numpy(np.flatnonzero(fit))
    best_loss, best_state = math.inf, None
    for _ in range(epochs):
        net.train()
        for chunk in fit_idx[torch.randperm(len(fit_idx))].split(128):
            opt.zero_grad()
            loss(net(xs[chunk]), ys[chunk]).backward()
            opt.step()
        net.eval()
        with torch.no_grad():
            tune_loss = float(loss(net(xs[tune]), ys[tune]))
        if tune_loss < best_loss:
            best_loss, best_state = tune_loss, {k: v.clone() for k, v in net.state_dict().items()}
    net.load_state_dict(best_state)
    with torch.no_grad():
        out = net(xs).numpy()
    return np.column_stack([out[:, 0] * d_std + d_mean, out[:, 1:3], 1 / (1 + np.exp(-out[:, 3]))])


def main(argv: list[str] | None = None) -> list[dict]:
    from lerobot_mobilevla.envs.generate_dataset import parse_tasks
    from lerobot_mobilevla.envs.quard import QUARD_TASKS
    from lerobot_mobilevla.envs.rollout import TurnPerturbation

    parser = docstring_parser(__doc__)
    parser.add_argument("--tasks", default="all", help=f"all (the QUARD tasks: {', '.join(QUARD_TASKS)}), or a comma list (vln too)")
    parser.add_argument("--episodes", type=int, default=12, help="episodes per task (half fit, a quarter tune, a quarter test)")
    parser.add_argument("--frame-stride", type=int, default=2, help="keep every n-th expert frame")
    parser.add_argument("--render-size", type=int, default=128, help="rendered frame side (px); each tower resizes it")
    parser.add_argument("--sizes", type=int, nargs="+", default=[64, 96, 128], help="tower input sides (px)")
    parser.add_argument("--towers", nargs="*", default=list(TOWERS), help=f"some of {', '.join(TOWERS)}")
    parser.add_argument("--policy-path", type=Path, default=None,
                        help="also probe this mobilevla_r1 checkpoint's RGB tower (at its own input size and tokens)")
    parser.add_argument("--tokens-per-image", type=int, default=4, help="tokens per frame the LLM would see (the tiny preset: 4)")
    parser.add_argument("--history-frames", type=int, nargs="+", default=[1],
                        help="memory frames a probe reads (itself and older ones), one row set each")
    parser.add_argument("--history-strides", type=int, nargs="+", default=[10],
                        help="control steps between memory frames (the policy's frame_stride: 10), one row set each")
    parser.add_argument("--perturb-rate", type=float, default=0.0, help="the generator's turn-rate perturbation of the expert (0: none)")
    parser.add_argument("--perturb-max-wz", type=float, default=TurnPerturbation.max_wz, help="its largest offset (rad/s)")
    parser.add_argument("--mlp-hidden", type=int, default=128)
    parser.add_argument("--mlp-epochs", type=int, default=60)
    parser.add_argument("--seed", type=int, default=0, help="seed of the random-init towers and of the MLP")
    parser.add_argument("--condition-on-target", action="store_true",
                        help="the probes also read the words of the instructed object's phrase")
    parser.add_argument("--json", type=Path, default=None, help="write the rows here")
    args = parser.parse_args(argv)
    tasks = list(QUARD_TASKS) if args.tasks == "all" else parse_tasks(args.tasks)
    if min(args.history_frames) < 1 or min(args.history_strides) < 1:
        raise SystemExit(f"--history-frames {args.history_frames} --history-strides {args.history_strides}: expected >= 1")
    try:
        perturbation = TurnPerturbation(args.perturb_rate, args.perturb_max_wz) if args.perturb_rate > 0 else None
    except ValueError as exc:
        raise SystemExit(f"--perturb-rate / --perturb-max-wz: {exc}") from exc
    towers = [(name, size, lambda name=name, size=size: build_tower(name, size, args.tokens_per_image, args.seed))
              for name in args.towers for size in args.sizes]
    if args.policy_path is not None:
        tower, size = policy_tower(args.policy_path)
        towers.append(("policy", size, lambda: tower))

    start = time.perf_counter()
    frames = expert_frames(tasks, args.episodes, args.frame_stride, args.render_size, perturbation)
    memories = [(count, stride) for count in args.history_frames for stride in (args.history_strides if count > 1 else [0])]
    counts = [int((frames.split == s).sum()) for s in range(3)]
    behind = ~frames.in_view & (np.abs(frames.bearing) < math.radians(BEHIND_DEG))
    remembered = ", ".join(f"{frames.rgb_in_view[memory_indices(frames, c, st)[behind, 1:]].any(1).mean():.2f} ({c} x {st})"
                           for c, st in memories if c > 1) or "-"  # the target in an older memory frame
    print(f"{len(frames.distance)} frames of {len(tasks)} tasks x {args.episodes} episodes (fit / tune / test frames {counts}), "
          f"{len(set(frames.target.tolist()))} instructed phrases of {target_words(frames).shape[1]} words, "
          f"in view {frames.in_view.mean():.2f}, out of view with a side {behind.mean():.2f} "
          f"({int(behind[frames.split == 2].sum())} test frames; the target in an older memory frame for {remembered} "
          f"of them), rendered in {time.perf_counter() - start:.0f} s; torch threads {torch.get_num_threads()}")
    print("target in view, per task: " + ", ".join(f"{task} {frames.in_view[frames.task == t].mean():.2f}" for t, task in enumerate(tasks)))
    test = frames.split == 2
    rows = [{"tower": "constant", "size": None, "history": 0, "stride": 0, "probe": "-", "features": 0,
             **scores(constant_prediction(frames), frames, test)}]
    for tower_name, size, make_tower in towers:
        began = time.perf_counter()
        per_frame = tower_features(make_tower(), frames.rgb)
        ms = 1000 * (time.perf_counter() - began) / len(per_frame)
        for history, stride in memories:
            x = per_frame[memory_indices(frames, history, stride)].reshape(len(frames.index), -1)
            if args.condition_on_target:
                x = np.hstack([x, target_words(frames)])
            for probe in ("ridge", "mlp"):
                pred = ridge_prediction(x, frames) if probe == "ridge" else mlp_prediction(x, frames, args.mlp_hidden, args.mlp_epochs, args.seed)
                rows.append({"tower": tower_name, "size": size, "history": history, "stride": stride, "probe": probe,
                             "features": x.shape[1],
                             "ms_per_frame": ms, **scores(pred, frames, test)})
                print(json.dumps(rows[-1]), flush=True)
    print("\n| tower | input px | memory frames x stride | probe | features | distance MAE (m) | bearing MAE (deg) | bearing MAE in view (deg) "
          f"| side in view (> {SIDE_DEG:g} deg) | side out of view (< {BEHIND_DEG:g} deg) | in-view balanced acc | tower ms/frame |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        memory = f"{r['history']} x {r['stride']}" if r["stride"] else str(r["history"] or "-")
        print(f"| {r['tower']} | {r['size'] or '-'} | {memory} | {r['probe']} | {r['features']} | {r['distance_mae_m']:.2f} | "
              f"{r['bearing_mae_deg']:.1f} | {r['bearing_in_view_mae_deg']:.1f} | {r['side_in_view_acc']:.2f} | "
              f"{r['side_out_of_view_acc']:.2f} | {r['in_view_balanced_acc']:.2f} | "
              f"{r.get('ms_per_frame', 0):.1f} |")
    if args.json:
        meta = {"argv": vars(args) | {"json": str(args.json), "policy_path": str(args.policy_path)}, "frames": counts,
                "cpu_count": os.cpu_count()}
        args.json.write_text(json.dumps({"settings": meta, "rows": rows}, indent=2))
    return rows


if __name__ == "__main__":
    main()
