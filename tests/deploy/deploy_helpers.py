"""Shared by the deploy tests and benchmarks/bench_async.py: the shipped checkpoint with another `n_action_steps`."""

from __future__ import annotations

import json
from pathlib import Path

CHECKPOINT = Path(__file__).resolve().parents[2] / "checkpoints" / "tiny_scenes_stop_sft"


def held_checkpoint(tmp_path: Path, n_action_steps: int, source: Path = CHECKPOINT) -> Path:
    """`source` linked file by file into `tmp_path/checkpoint`, its config holding each decision `n_action_steps`
    control steps (LeRobot's policy server loads the saved config: no overrides)."""
    out = tmp_path / "checkpoint"
    out.mkdir()
    for item in source.iterdir():
        if item.name != "config.json":
            (out / item.name).symlink_to(item)
    config = json.loads((source / "config.json").read_text())
    (out / "config.json").write_text(json.dumps({**config, "n_action_steps": n_action_steps}))
    return out
