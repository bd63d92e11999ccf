#!/usr/bin/env python
"""Run a command and record its peak memory: the kernel's `ru_maxrss` of the command's process tree.

    python scripts/peak_rss.py <result.json> <command> [args ...]

Writes `{"peak_rss_mb": MiB, "returncode": int}` to `result.json` and exits with the command's code.
`ru_maxrss` is the largest resident set of the command or of any process it waited for (eval.py's
`lerobot-eval` runs). A process started by exec counts its parent's high-water mark too (the child shares
or copies the parent's memory until exec), so a large parent (train.py after it loaded a policy, or pytest)
would be counted in every stage: this launcher is that parent instead, stdlib only (about 10 MiB).
Stdout and stderr pass through; Ctrl-C reaches the command (same process group) and this launcher waits.
"""

import json
import os
import signal
import subprocess
import sys
from pathlib import Path


def main() -> int:
    if len(sys.argv) < 3:
        raise SystemExit(f"usage: {Path(__file__).name} <result.json> <command> [args ...]")
    result, command = Path(sys.argv[1]), sys.argv[2:]
    proc = subprocess.Popen(command)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the command gets the terminal's Ctrl-C; we report its end
    _, status, usage = os.wait4(proc.pid, 0)
    code = os.waitstatus_to_exitcode(status)
    result.write_text(json.dumps({"peak_rss_mb": usage.ru_maxrss / 1024, "returncode": code}))  # KiB on Linux
    return code if code >= 0 else 128 - code


if __name__ == "__main__":
    sys.exit(main())
