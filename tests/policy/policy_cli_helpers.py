"""Running the real LeRobot CLIs in a subprocess, offline, for the policy's end-to-end tests."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from cli_env import cli_env

BIN = Path(sys.executable).parent


def run_cli(args: list[str], tmp_path: Path, timeout: int = 420) -> subprocess.CompletedProcess:
    env = cli_env(tmp_path, threads=2)
    return subprocess.run(args, capture_output=True, text=True, timeout=timeout, env=env)
