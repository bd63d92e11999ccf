"""Running the real LeRobot CLIs in a subprocess, offline, for the policy's end-to-end tests."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

BIN = Path(sys.executable).parent


def run_cli(args: list[str], tmp_path: Path, timeout: int = 420) -> subprocess.CompletedProcess:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_LEROBOT_HOME": str(tmp_path / "hf_lerobot"), "OMP_NUM_THREADS": "2"}
    return subprocess.run(args, capture_output=True, text=True, timeout=timeout, env=env)
