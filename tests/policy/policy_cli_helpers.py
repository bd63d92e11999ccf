"""Running the real LeRobot CLIs in a subprocess, offline, for the policy's end-to-end tests."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from cli_env import cli_env

BIN = Path(sys.executable).parent


def run_cli(args: list[str], tmp_path: Path, timeout: int = 420, threads: int = 1) -> subprocess.CompletedProcess:
    """`args` run to the end with `threads` torch threads a process; past `timeout` s, a failure showing the output's
    tail (where it stood)."""
    env = cli_env(tmp_path, threads=threads)
    try:
        return subprocess.run(args, capture_output=True, text=True, timeout=timeout, env=env)
    except subprocess.TimeoutExpired as late:
        tail = "".join(part.decode(errors="replace") if isinstance(part, bytes) else part
                       for part in (late.stdout or "", late.stderr or ""))[-4000:]
        raise AssertionError(f"{args[:4]}... still running after {timeout} s; its output ends:\n{tail}") from None
