"""Async inference for real, on 127.0.0.1: LeRobot's own policy server started by our launcher
(`python -m lerobot_mobilevla.deploy.policy_server`) serves the shipped checkpoint, and LeRobot's unchanged
`robot_client` drives `--robot.type=mobilevla_sim` with it over gRPC. The robot receives whole commands
(the action id included) and walks toward its goal; each chunk is one decision held for the checkpoint's
`n_action_steps`, and the server starts a decision before the client's queue is empty (the launcher's
`--obs_similarity_atol` default). How often the queue still runs dry depends on the decision time, i.e. on the
machine's load: benchmarks/bench_async.py measures it, this test does not."""

from __future__ import annotations

import json
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from cli_env import cli_env
from deploy_helpers import held_checkpoint

from lerobot_mobilevla.cot import DEFAULT_ACTIONS
from lerobot_mobilevla.robots.instruction import scene_instruction
from lerobot_mobilevla.robots.sim_robot import ACTION_NAMES

pytest.importorskip("grpc", reason="the [async] extra (grpcio) is not installed")
STOP_S = 90  # how long a process may take to exit after Ctrl-C
HOLD = 5  # n_action_steps of the served copy: one decision a 0.5 s chunk at 10 Hz
pytestmark = pytest.mark.e2e


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(predicate, timeout_s: float, what: str, proc: subprocess.Popen) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return
        assert proc.poll() is None, f"{what}: the process exited with {proc.returncode}"
        time.sleep(0.5)
    raise AssertionError(f"{what}: not within {timeout_s} s")


def ctrl_c_reaches_it() -> None:
    """Popen's preexec_fn: SIGINT back to its default. A test run started in the background of a shell without job
    control (`nohup make test &`) hands its children SIGINT ignored, and Python then installs no KeyboardInterrupt."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def stop_or_dump(proc: subprocess.Popen | None) -> bool:
    """Ctrl-C `proc` and wait `STOP_S`; True when it exited (or never ran). One that overstays gets SIGABRT, on
    which Python's faulthandler (`PYTHONFAULTHANDLER=1`) writes every thread's stack to its stderr, then SIGKILL."""
    if proc is None or proc.poll() is not None:
        return True
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(timeout=STOP_S)  # a loaded 2-core machine: the client joins its receiver thread
        return True
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGABRT)
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        return False


def test_lerobot_policy_server_and_robot_client_drive_the_sim_robot(tmp_path):
    port, commands_log = free_port(), tmp_path / "commands.jsonl"
    env = {**cli_env(tmp_path), "PYTHONFAULTHANDLER": "1"}  # SIGABRT dumps every thread's stack (stop_or_dump)
    server_log, client_log = (tmp_path / "server.log").open("w+"), (tmp_path / "client.log").open("w+")
    server = subprocess.Popen([sys.executable, "-m", "lerobot_mobilevla.deploy.policy_server", "--host=127.0.0.1",
                               f"--port={port}", "--fps=10"], stdout=server_log, stderr=subprocess.STDOUT, env=env,
                              cwd=tmp_path, preexec_fn=ctrl_c_reaches_it)  # LeRobot's async logger writes ./logs/
    client = None
    try:
        wait_for(lambda: "PolicyServer started" in Path(server_log.name).read_text(), 240, "server start", server)
        client = subprocess.Popen(
            [sys.executable, "-m", "lerobot.async_inference.robot_client", f"--server_address=127.0.0.1:{port}",
             "--robot.type=mobilevla_sim", "--robot.task=go_to", "--robot.seed=0", "--robot.image_size=64",
             f"--robot.command_log={commands_log}", f"--robot.calibration_dir={tmp_path / 'calib'}",
             f"--task={scene_instruction('go_to', 0)}", "--policy_type=mobilevla_r1",
             f"--pretrained_name_or_path={held_checkpoint(tmp_path, HOLD)}", "--policy_device=cpu",
             f"--actions_per_chunk={HOLD}", "--chunk_size_threshold=0.5", "--aggregate_fn_name=latest_only",
             "--fps=10"],
            stdout=client_log, stderr=subprocess.STDOUT, env=env, cwd=tmp_path, preexec_fn=ctrl_c_reaches_it)
        wait_for(lambda: commands_log.is_file() and len(commands_log.read_text().splitlines()) >= 3 * HOLD, 240,
                 "15 commands at the robot", client)
    finally:
        killed = [name for proc, name in ((client, "robot_client"), (server, "policy_server"))
                  if not stop_or_dump(proc)]  # the client first: its Ctrl-C stops and disconnects the robot
    server_text = Path(server_log.name).read_text()
    assert "Policy type: mobilevla_r1" in server_text
    assert f"action shape: torch.Size([1, {HOLD}, 4])" in server_text  # one decision, held for the chunk
    assert "mobilevla_r1 decision: episode 0 frame - -> " in server_text  # the reasoning, logged by the server
    # a decision on an observation sent while the queue still held commands (LeRobot's atol=1 would have skipped
    # it as "similar": a mobile base's state barely moves); timestep 0 excluded (the start races the first decision)
    early = [int(n) for n in re.findall(r"Running inference for observation #(\d+) \(must_go: False\)", server_text)]
    assert any(n > 0 for n in early), server_text[-3000:]
    received = [json.loads(line) for line in commands_log.read_text().splitlines()]
    for line in received:
        assert list(line["received"]) == list(ACTION_NAMES)
        assert line["received"]["action_id.pos"] in range(len(DEFAULT_ACTIONS))
    assert received[-1]["goal_distance_m"] < received[0]["goal_distance_m"] - 0.2, (received[0], received[-1])
    assert not killed, f"did not stop within {STOP_S} s of Ctrl-C: {killed}; their stacks:\n" + "\n".join(
        f"--- {name}\n" + Path(log.name).read_text()[-6000:] for name, log in (("robot_client", client_log),
                                                                      ("policy_server", server_log)) if name in killed)
    assert "Client stopped" in Path(client_log.name).read_text()
