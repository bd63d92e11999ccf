"""LeRobot 0.6.1's own `lerobot-rollout --strategy.type=base` drives `--robot.type=unitree_go2` with its front
camera, for real, against our stand-in Go2 (`python -m lerobot_mobilevla.robots.unitree_go2_standin --legged`:
the MuJoCo legged Go2, its egocentric render served as the front camera's JPEG) over DDS on `lo`, both in
subprocesses. The checkpoint is a tiny RGB-only one (the shipped ones need depth, which the front camera does not
give) fitted in a few seconds to answer one move beyond the robot's limits (an untrained one only stops): it walks
the same way whatever it sees, so "toward a goal" is a fixed heading here. Checked: rollout runs for its duration
and exits 0; every control step made a decision, logged (their rate: benchmarks/bench_go2_rollout.py); the sport
calls the stand-in received are those the decisions make after the robot's limits (`Move` api 1008 JSON = the
clamped command, else `StopMove` 1003), starting and ending with `StopMove`; the legged sim body walked."""

from __future__ import annotations

import json
import math
import os
import subprocess
import time

import pytest
from cli_env import cli_env
from go2_rollout import FITTED, rollout_command, start_standin, wait_ready
from go2_sport import MOVE, STOP, sport_call
from rgb_checkpoint import rgb_only_checkpoint

from lerobot_mobilevla.robots import UnitreeGo2Config

pytest.importorskip("unitree_sdk2py", reason="the [go2] extra (unitree-sdk2py-dimos) is not installed")

DOMAIN = 1 + os.getpid() % 99  # 1..99: apart from test_unitree_go2.py's 100..229 (its domains and its no-Go2 domain)
DURATION_S = 4
pytestmark = pytest.mark.e2e


def expected_moves(decisions: list[dict]) -> list[dict]:
    """The `Move` JSON each logged decision makes after the robot's default limits (non-moves: none)."""
    calls = (sport_call(d["command"], UnitreeGo2Config()) for d in decisions)
    return [parameter for api, parameter in calls if api == MOVE]


def test_lerobot_rollout_drives_the_go2_standin_over_dds(tmp_path):
    env = cli_env(tmp_path)
    env.pop("DISPLAY", None)
    calls_log, reasoning = tmp_path / "calls.jsonl", tmp_path / "reasoning.jsonl"
    standin = start_standin(DOMAIN, env, tmp_path / "standin.err", log=calls_log)
    try:
        checkpoint = rgb_only_checkpoint(tmp_path / "rgb_only", height=48, width=64, fit=FITTED)  # meanwhile the stand-in starts
        wait_ready(standin, tmp_path / "standin.err")
        started = time.monotonic()
        done = subprocess.run(rollout_command(checkpoint, reasoning, DOMAIN, tmp_path / "calib", width=64, height=48, fps=10,
                                              seconds=DURATION_S),
                              capture_output=True, text=True, env=env, stdin=subprocess.DEVNULL, timeout=300)
        log = done.stdout + done.stderr
        assert done.returncode == 0, log[-4000:]
        assert time.monotonic() - started >= DURATION_S and f"Duration limit reached ({DURATION_S}s)" in log
    finally:
        standin.terminate()
        standin.communicate(timeout=30)

    decisions = [json.loads(line) for line in reasoning.read_text().splitlines()]
    # a decision at every control step of the run (frame k, decision k), more than one of them; how many the run
    # holds depends on the CPU share the loaded machine gives it: the rate is benchmarks/bench_go2_rollout.py's
    steps = [(d["episode"], d["frame"], d["decision"]) for d in decisions]
    assert len(steps) >= 2 and steps == [(0, k, k) for k in range(len(steps))], steps
    assert "mobilevla_r1 decision: episode 0 frame 0 -> " in log
    calls = [json.loads(line) for line in calls_log.read_text().splitlines()]
    assert calls[0]["api_id"] == STOP and calls[-1]["api_id"] == STOP, calls[:3] + calls[-3:]  # connect, disconnect
    assert {c["api_id"] for c in calls} <= {MOVE, STOP}  # no gesture: the policy chose none
    moves = [c["parameter"] for c in calls if c["api_id"] == MOVE]
    distinct = [m for i, m in enumerate(moves) if i == 0 or m != moves[i - 1]]  # Move is re-sent at control_hz
    expected = expected_moves(decisions)
    assert expected and expected[0] == pytest.approx({"x": 0.5, "y": 0.3, "z": 0.8}), decisions[:3]  # fitted, clamped
    assert distinct == [m for i, m in enumerate(expected) if i == 0 or m != expected[i - 1]]  # exactly what was sent
    assert all(c["parameter"] == {} for c in calls if c["api_id"] == STOP)
    start, end = calls[0]["pose"], calls[-1]["pose"]  # at connect, at disconnect
    # The stand-in walks the legged sim in real time on the same loaded CPU, so how far it gets in DURATION_S is not a
    # tracking figure (tracking: tests/envs/test_go2_legged.py, benchmarks/bench_go2_backend.py): the received Moves
    # moved the body, no more (of two fresh-clone runs, one passed a 0.3 m and 0.3 rad bound, the other walked 0.16 m and turned 0.01 rad).
    assert math.dist(start[:2], end[:2]) > 0.05 or abs(end[2] - start[2]) > 0.05, (start, end)
