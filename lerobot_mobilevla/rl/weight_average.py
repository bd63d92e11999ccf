"""Average the weights of GRPO runs that started from the same SFT checkpoint into one checkpoint (a "model soup").

Each GRPO run's change to its SFT model is the same expected signal plus its own noise (at 4 starts a step we
measured a step's gradient to be mostly noise). Averaging K runs keeps the shared change and shrinks the noise,
as a K times larger batch would, but from runs made apart (the idea of model soups, Wortsman et al. 2022, and of
weight-averaged rewarded policies, WARP, Rame et al. 2024). With LoRA runs the average is taken over the merged
weights, so the soup's weight is the SFT weight plus the mean of the runs' `scaling * B_k @ A_k`:

    W_soup = sum_k w_k * (W_0 + scaling_k * B_k @ A_k)        with sum_k w_k = 1 (uniform by default)

The GRPO stage's `rounds` / `runs_per_round` run this after each round of same-init runs (`rl.stage`).

The soup is written in LeRobot's `pretrained_model` layout without an adapter (`use_lora: false`, as the SFT
checkpoint), with the first checkpoint's tokenizer and processors, and a `weight_average.json` naming its
sources and weights. Refused, naming the file and field: a directory that is no checkpoint, checkpoints whose
configs differ (other than their LoRA fields), whose weights differ in names or shapes, whose vocabularies or
normalisation statistics differ, and an output directory that already holds files.

    python -m lerobot_mobilevla.rl.weight_average --checkpoint outputs/grpo_s0/pretrained_model \\
      --checkpoint outputs/grpo_s2000/pretrained_model --out outputs/soup/pretrained_model
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file

from lerobot_mobilevla.cli import docstring_parser

from .policy_bridge import load_checkpoint, merge_adapter, save_checkpoint

#: config fields that may differ between the averaged checkpoints: the adapter's own (merged away) and where
#: the tokenizer was first read from.
IGNORED_CONFIG_FIELDS = ("use_lora", "lora_r", "lora_alpha", "lora_dropout", "lora_target_modules", "tokenizer_name_or_path")
RECORD = "weight_average.json"


def merged_state_dict(policy: Any) -> dict[str, torch.Tensor]:
    """The policy's weights with any LoRA adapter merged into its base layers (names as in an SFT checkpoint)."""
    merge_adapter(policy)
    return {name: tensor.detach().clone() for name, tensor in policy.state_dict().items()}


def _comparable_config(path: Path) -> dict:
    """The checkpoint's policy config as loading reads it (a field an older checkpoint lacks takes its default),
    less the fields averaging may ignore."""
    from lerobot_mobilevla.policy.configuration_mobilevla_r1 import MobileVLAR1Config

    config = dataclasses.asdict(MobileVLAR1Config.from_pretrained(path))
    return {key: value for key, value in config.items() if key not in IGNORED_CONFIG_FIELDS}


def _check_same_setup(paths: Sequence[Path]) -> None:
    """ValueError naming the checkpoint and field where `paths[k]` differs from `paths[0]` in what averaging keeps
    from the first one: the config (but its LoRA fields), the vocabulary, the processors' statistics."""
    first = paths[0]
    first_config = _comparable_config(first)
    first_vocab = json.loads((first / "tokenizer.json").read_text())["model"]["vocab"]
    first_stats = {f.name: load_file(f) for f in sorted(first.glob("policy_*processor*.safetensors"))}
    for path in paths[1:]:
        config = _comparable_config(path)
        for key in sorted(set(first_config) | set(config)):
            if first_config.get(key) != config.get(key):
                raise ValueError(f"{path / 'config.json'}: field {key!r} is {config.get(key)!r}, {first / 'config.json'} "
                                 f"has {first_config.get(key)!r}; only checkpoints of one model can be averaged")
        if json.loads((path / "tokenizer.json").read_text())["model"]["vocab"] != first_vocab:
            raise ValueError(f"{path / 'tokenizer.json'}: its vocabulary differs from {first / 'tokenizer.json'}'s")
        stats = {f.name: load_file(f) for f in sorted(path.glob("policy_*processor*.safetensors"))}
        if sorted(stats) != sorted(first_stats):
            raise ValueError(f"{path}: processor files {sorted(stats)}, {first} has {sorted(first_stats)}")
        for name, tensors in stats.items():
            for key, value in tensors.items():
                other = first_stats[name].get(key)
                if other is None or other.shape != value.shape or not torch.equal(other, value):
                    raise ValueError(f"{path / name}: statistic {key!r} differs from {first / name}'s; the checkpoints "
                                     "must normalise their inputs alike")


def average_state_dicts(state_dicts: Sequence[dict[str, torch.Tensor]], weights: Sequence[float],
                        names: Sequence[str]) -> dict[str, torch.Tensor]:
    """sum_k weights[k] * state_dicts[k] for floating tensors; other tensors (integer buffers) must be equal.
    ValueError naming `names[k]` and the tensor when the names or shapes differ from the first's."""
    first = state_dicts[0]
    for name, state in zip(names[1:], state_dicts[1:], strict=True):
        missing, extra = sorted(set(first) - set(state)), sorted(set(state) - set(first))
        if missing or extra:
            raise ValueError(f"{name}: weights {missing[:3]} missing and {extra[:3]} extra against {names[0]}")
        for key, tensor in state.items():
            if tensor.shape != first[key].shape:
                raise ValueError(f"{name}: weight {key!r} has shape {tuple(tensor.shape)}, {names[0]} {tuple(first[key].shape)}")
    averaged = {}
    for key, tensor in first.items():
        if tensor.is_floating_point():
            averaged[key] = sum(w * state[key].double() for w, state in zip(weights, state_dicts, strict=True)).to(tensor.dtype)
        else:
            for name, state in zip(names[1:], state_dicts[1:], strict=True):
                if not torch.equal(state[key], tensor):
                    raise ValueError(f"{name}: non-float tensor {key!r} differs from {names[0]}'s and cannot be averaged")
            averaged[key] = tensor.clone()
    return averaged


def average_checkpoints(checkpoints: Sequence[str | Path], out: str | Path, weights: Sequence[float] | None = None) -> Path:
    """Write the weighted average of `checkpoints` (`pretrained_model` dirs of one model, >= 2) at `out` -> `out`.

    weights: one per checkpoint, >= 0, normalised to sum 1 (default uniform). `out` must not hold files yet."""
    paths = [Path(c) for c in checkpoints]
    out = Path(out)
    if len(paths) < 2:
        raise ValueError(f"weight average: got {len(paths)} checkpoint(s); expected at least 2")
    weights = [1.0] * len(paths) if weights is None else [float(w) for w in weights]
    if len(weights) != len(paths):
        raise ValueError(f"weight average: {len(weights)} weights for {len(paths)} checkpoints; expected one each")
    if any(not (math.isfinite(w) and w >= 0) for w in weights) or sum(weights) <= 0:
        raise ValueError(f"weight average: weights {weights}; expected finite values >= 0, not all zero")
    weights = [w / sum(weights) for w in weights]
    if out.exists() and any(out.iterdir()):
        raise FileExistsError(f"{out}: already holds files; give an empty or new directory (nothing is overwritten)")
    for path in paths:
        for name in ("config.json", "model.safetensors", "tokenizer.json"):
            if not (path / name).is_file():
                raise FileNotFoundError(f"{path}: not a pretrained_model directory (no {name})")
    _check_same_setup(paths)
    loaded = [load_checkpoint(path, device="cpu") for path in paths]
    states = [merged_state_dict(policy) for policy, _, _ in loaded]
    averaged = average_state_dicts(states, weights, [str(p) for p in paths])
    policy, preprocessor, postprocessor = loaded[0]
    policy.load_state_dict(averaged)
    save_checkpoint(policy, preprocessor, postprocessor, out)
    record = {"method": "uniform average of merged weights" if len(set(weights)) == 1 else "weighted average of merged weights",
              "checkpoints": [str(p) for p in paths], "weights": weights}
    (out / RECORD).write_text(json.dumps(record, indent=2) + "\n")
    return out


def main(argv: Sequence[str] | None = None) -> int:
    parser = docstring_parser(__doc__, prog="python -m lerobot_mobilevla.rl.weight_average")
    parser.add_argument("--checkpoint", action="append", required=True, metavar="DIR",
                        help="a pretrained_model directory; give it once per checkpoint (at least two)")
    parser.add_argument("--weight", action="append", type=float, metavar="W",
                        help="one weight per --checkpoint, in the same order (default: uniform)")
    parser.add_argument("--out", required=True, metavar="DIR", help="where the averaged pretrained_model is written (new or empty)")
    args = parser.parse_args(argv)
    try:
        out = average_checkpoints(args.checkpoint, args.out, args.weight)
    except (ValueError, FileNotFoundError, FileExistsError) as error:
        parser.error(str(error))
    print(f"averaged {len(args.checkpoint)} checkpoints -> {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
