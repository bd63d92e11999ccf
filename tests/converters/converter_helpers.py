"""Helpers for the converter tests: fixture paths and running the real CLI in a subprocess."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures" / "converters"
R2R_FIXTURE = FIXTURES / "r2r_vlnce_v1-3_preprocessed"
QUARD_REAL_FRAME = FIXTURES / "quard" / "go_avoid_green_cube_000000_image_000.png"


def run_cli(*args: str, timeout: float = 240, env: dict | None = None) -> subprocess.CompletedProcess:
    """Run ``python -m dataset_converters ...`` in a subprocess; returns the completed process."""
    full_env = {**os.environ, "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1", **(env or {})}
    return subprocess.run(
        [sys.executable, "-m", "dataset_converters", *args, "--no-progress"] if args and args[0] != "--help"
        else [sys.executable, "-m", "dataset_converters", *args],
        capture_output=True, text=True, timeout=timeout, env=full_env,
    )


