"""How much GRPO runs from one SFT checkpoint share: each run's change Delta_k = (its merged weights - the SFT's),
flattened over every floating weight, with its norm, and the cosine between each pair of runs.

A change that kept one direction grows linearly in the steps, noise as their square root; two runs whose changes
share a part S have cos = |S|^2 / |Delta|^2 (LoRA runs with different adapter inits can share at most about r / d,
the overlap of their random subspaces). Used for the weight-average section of docs/EXPERIMENTS.md:

    python research/run_change_similarity.py --sft checkpoints/tiny_scenes_memory_sft \\
      --run outputs/soup/keeplast_s0/pretrained_model --run outputs/soup/keeplast_s4000/pretrained_model
"""

from __future__ import annotations

import itertools

import torch
from safetensors.torch import load_file

from lerobot_mobilevla.cli import docstring_parser


def main(argv: list[str] | None = None) -> None:
    parser = docstring_parser(__doc__)
    parser.add_argument("--sft", required=True, help="the SFT pretrained_model directory the runs started from")
    parser.add_argument("--run", action="append", required=True, help="a run's pretrained_model directory (repeat)")
    args = parser.parse_args(argv)
    from lerobot_mobilevla.rl.policy_bridge import load_checkpoint
    from lerobot_mobilevla.rl.weight_average import merged_state_dict

    base = load_file(f"{args.sft}/model.safetensors")
    deltas = []
    for path in args.run:
        state = merged_state_dict(load_checkpoint(path, device="cpu")[0])
        deltas.append(torch.cat([(state[k].double() - base[k].double()).flatten() for k in sorted(base)
                                 if base[k].is_floating_point()]))
    for path, delta in zip(args.run, deltas, strict=True):
        print(f"|Delta| = {delta.norm().item():.4f}  {path}")
    for (i, a), (j, b) in itertools.combinations(enumerate(deltas), 2):
        print(f"cos(run {i}, run {j}) = {torch.nn.functional.cosine_similarity(a, b, dim=0).item():.3f}")


if __name__ == "__main__":
    main()
