"""The stand-in Go2 process and LeRobot's `lerobot-rollout` command line that drives it over DDS on `lo`, shared by
tests/robots/test_go2_rollout_e2e.py and benchmarks/bench_go2_rollout.py (the same run: one checks it, one times it)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from lerobot_mobilevla.cot import DEFAULT_ACTIONS

FITTED = [0.8, 0.4, 1.2, float(DEFAULT_ACTIONS.index("move"))]  # one move within the policy's limits, not the robot's


def start_standin(domain: int, env: dict, stderr: Path, log: Path | None = None) -> subprocess.Popen:
    """`python -m lerobot_mobilevla.robots.unitree_go2_standin --legged` on DDS `domain` (its sport calls to `log`),
    started, not yet ready: `wait_ready` it. Its stderr goes to the file `stderr` (a pipe nobody reads while the
    rollout runs could fill and stall it)."""
    command = [sys.executable, "-m", "lerobot_mobilevla.robots.unitree_go2_standin", "--domain", str(domain),
               "--interface", "lo", "--legged"] + (["--log", str(log)] if log is not None else [])
    with stderr.open("w") as err:
        return subprocess.Popen(command, stdout=subprocess.PIPE, stderr=err, text=True, env=env)


def wait_ready(standin: subprocess.Popen, stderr: Path) -> None:
    """Block until the stand-in prints its ready line; RuntimeError with the tail of its `stderr` file when it exits first."""
    for line in standin.stdout:
        if line.startswith("stand-in Go2 ready"):
            return
    standin.wait(timeout=30)
    raise RuntimeError(f"the stand-in Go2 exited before it was ready:\n{stderr.read_text()[-3000:]}")


def rollout_command(checkpoint: Path, reasoning: Path, domain: int, calibration_dir: Path, width: int, height: int,
                    fps: int, seconds: float) -> list[str]:
    """`lerobot-rollout --strategy.type=base` of `checkpoint` on `--robot.type=unitree_go2` with its (height, width)
    front camera at `fps` for `seconds`, each decision logged to `reasoning` (JSON lines)."""
    return [str(Path(sys.executable).parent / "lerobot-rollout"), "--strategy.type=base", f"--policy.path={checkpoint}",
            f"--policy.reasoning_log={reasoning}", "--robot.type=unitree_go2", f"--robot.domain_id={domain}",
            "--robot.network_interface=lo", "--robot.front_camera=true", f"--robot.front_camera_width={width}",
            f"--robot.front_camera_height={height}", f"--robot.calibration_dir={calibration_dir}",
            "--task=go to the red chair", f"--fps={fps}", f"--duration={seconds}", "--play_sounds=false"]
