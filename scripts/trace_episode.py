"""Trace a mobilevla_r1 checkpoint through held-out episodes of our MuJoCo world, step by step.

    MUJOCO_GL=egl python scripts/trace_episode.py --policy-path outputs/tiny_results/sft/step/checkpoints/last/pretrained_model \\
        --task go_to --seeds 10000,10001,10002 [--every 10] [--n-action-steps 5] [--image-size 64]

For each seed: the instruction, then every `--every` control steps the distance from the body to the
episode's goal (m) and its bearing from the heading (deg, left positive; `*` when the target is in the camera's
view), the command executed `[vx m/s, vy m/s, wz rad/s, action_id]` and the reasoning the
policy wrote for it; at the end the closest and the final distance, whether it called `stop`, and the
task's success; last, one line per episode, the share of control steps with the target in view, and how often a
moving command turned to the goal's side (with the target in view and out of it; the expert's own turns follow
its path, not the side alone). The observations reach the policy as in `lerobot-eval` (LeRobot's preprocess, our env
processor, the checkpoint's own pre/post-processors). Use it to see why an evaluation fails.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from lerobot_mobilevla.cli import docstring_parser

#: a control step counts for the turn-side tally when the goal is this far off the heading and the turn this fast
OFF_HEADING_DEG, TURNING_WZ = 10.0, 0.05


def main(argv: list[str] | None = None) -> None:
    p = docstring_parser(__doc__)
    p.add_argument("--policy-path", type=Path, required=True, help="a mobilevla_r1 pretrained_model directory")
    p.add_argument("--task", default="go_to", help="a QUARD task, or 'vln'")
    p.add_argument("--seeds", default="10000", help="comma-separated episode seeds (eval.py uses 10000..)")
    p.add_argument("--every", type=int, default=10, help="print every N control steps (and the last)")
    p.add_argument("--n-action-steps", type=int, default=5, help="control steps a decision is held (eval.py's default 5)")
    p.add_argument("--image-size", type=int, default=None, help="env image size (default: the checkpoint's RGB size)")
    p.add_argument("--temperature", type=float, default=0.0,
                   help="sample at this temperature as eval.py's T 0.7 runs do (seeded by the episode seed); 0: the checkpoint's decoding")
    args = p.parse_args(argv)
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from lerobot_mobilevla.rl.policy_bridge import load_checkpoint_for_cli
    from lerobot_mobilevla.rl.rollouts import env_for_policy, env_observations_to_batch

    policy, pre, post = load_checkpoint_for_cli(args.policy_path)
    policy.config.n_action_steps = args.n_action_steps
    if args.temperature > 0:
        policy.config.do_sample, policy.config.temperature = True, args.temperature
    use_points = policy.config.has_points_input
    env = env_for_policy(policy.config, "vln" if args.task == "vln" else "quard", args.task, args.image_size)
    endings, turns = [], {True: [0, 0], False: [0, 0]}  # target in view -> [turned to the goal's side, counted]
    in_view_steps = all_steps = 0
    moving = [i for i, name in enumerate(policy.config.actions) if name in ("move", "crawl")]
    try:
        for seed in (int(s) for s in args.seeds.split(",")):
            torch.manual_seed(seed)
            obs, _ = env.reset(seed=seed)
            policy.reset()
            episode = env.episode
            print(f"\nseed {seed}: {episode.instruction!r}; start {np.round(env.world.pose, 2).tolist()}, "
                  f"goal {np.round(episode.goal_xy, 2).tolist()}")
            closest, step = float("inf"), 0
            while True:
                seen_bearing, seen_in_view = env.goal_bearing_deg(), env.target_in_view()
                in_view_steps, all_steps = in_view_steps + int(seen_in_view), all_steps + 1
                batch = env_observations_to_batch([obs], [episode.instruction], policy.config.depth_unit, use_points)
                with torch.no_grad():
                    command = post(policy.select_action(pre(batch)))[0].numpy()
                if int(round(float(command[3]))) in moving and abs(seen_bearing) > OFF_HEADING_DEG and abs(command[2]) > TURNING_WZ:
                    turns[seen_in_view][0] += int(np.sign(command[2]) == np.sign(seen_bearing))
                    turns[seen_in_view][1] += 1
                obs, _, terminated, truncated, info = env.step(command)
                distance = float(np.linalg.norm(env.world.pose[:2] - episode.goal_xy))
                closest = min(closest, distance)
                bearing = f"{env.goal_bearing_deg():+4.0f}{'*' if env.target_in_view() else ' '}"
                if step % args.every == 0 or terminated or truncated:
                    print(f"  step {step:3d}  d={distance:5.2f} m  bearing={bearing} deg  command={[round(float(x), 2) for x in command]}  "
                          f"{policy.last_reasoning[0] if policy.last_reasoning else ''}")
                step += 1
                if terminated or truncated:
                    break
            print(f"  end after {step} steps: closest {closest:.2f} m, final {distance:.2f} m, "
                  f"called stop: {terminated}, success: {bool(info['is_success'])}")
            ending = "success" if info["is_success"] else "failed stop" if terminated else "time-out"
            endings.append(f"seed {seed}: {ending}, {distance:.2f} m, bearing {bearing} deg, {step} steps")
        print("\nendings (bearing from the heading; * the target in view):\n  " + "\n  ".join(endings))
        print(f"target in view in {in_view_steps}/{all_steps} control steps")
        print(f"turned to the goal's side (control steps moving, the goal > {OFF_HEADING_DEG:g} deg off the heading, "
              f"|wz| > {TURNING_WZ:g} rad/s): target in view {turns[True][0]}/{turns[True][1]}, "
              f"out of view {turns[False][0]}/{turns[False][1]}")
    finally:
        env.close()


if __name__ == "__main__":
    main()
