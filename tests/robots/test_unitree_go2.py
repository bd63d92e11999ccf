"""`--robot.type=unitree_go2` against our stand-in Go2 (the SDK's `Server("sport")` + an `rt/sportmodestate`
publisher of the MuJoCo legged Go2 walking in real time) over real DDS on `lo`, on a DDS domain of this test
run. The stand-in runs in this process; the policy-like clients (`go2_client.py`) run in subprocesses, so
every command crosses processes over DDS: the api ids and JSON of a command sequence, clamping, the
watchdog, SIGTERM mid-episode, no Go2 at all. The measured state of the simulated legs, exceptions and
dry_run are checked with an in-process client."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from go2_sport import GESTURE_API_IDS, MOVE, STOP, sport_call
from lerobot.robots.utils import make_robot_from_config
from lerobot.utils.feature_utils import hw_to_dataset_features

from lerobot_mobilevla.cot import DEFAULT_ACTIONS
from lerobot_mobilevla.envs.world import STATE_NAMES
from lerobot_mobilevla.robots import UnitreeGo2, UnitreeGo2Config
from lerobot_mobilevla.robots.sim_robot import ACTION_NAMES, vector_to_action
from lerobot_mobilevla.robots.unitree_go2_standin import StandInGo2

CLIENT = Path(__file__).with_name("go2_client.py")
DOMAIN = 100 + os.getpid() % 100  # this run's own domain: parallel runs on one machine do not cross-talk
HELLO = GESTURE_API_IDS["hello"]
WATCHDOG_S = 1.0  # go2_client.WATCHDOG_S
ID = DEFAULT_ACTIONS.index
pytestmark = pytest.mark.e2e  # subprocess clients (each pays the imports): started first in make test


@pytest.fixture(scope="module")
def standin():
    go2 = StandInGo2(DOMAIN, "lo", legged=True).start()
    yield go2
    go2.stop()


def client(scenario: str, domain: int = DOMAIN) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, str(CLIENT), str(domain), scenario], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.fixture(scope="module")
def parked_client():
    """The kill test's client, started early so that its imports overlap the sequence test; it connects
    when told to on stdin."""
    proc = client("forever")
    yield proc
    if proc.poll() is None:
        proc.kill()


def marks(stdout: str) -> dict[str, float]:
    lines = (json.loads(line) for line in stdout.splitlines() if line.startswith('{"mark"'))
    return {m["mark"]: m["t"] for m in lines}


def collapsed(calls: list[dict]) -> list[tuple[int, dict]]:
    """(api_id, parameter) of the calls with consecutive repeats merged (Move is re-sent at control_hz)."""
    out: list[tuple[int, dict]] = []
    for c in calls:
        item = (c["api_id"], c["parameter"])
        if not out or out[-1] != item:
            out.append(item)
    return out


def expected_api_sequences(stdout: str) -> list[list[int]]:
    """The api ids (`collapsed`) the stand-in may receive for the client's printed sends: connect's StopMove, each
    send's `sport_call`, the watchdog's StopMove after the last. Where the client's loop stalled past the watchdog
    between two sends (a loaded machine), the watchdog may have stopped the Go2 there (then the next command starts
    again) or, its own thread as late, not: both sequences are listed; everywhere else the one sequence."""
    cfg = UnitreeGo2Config(allowed_gestures=["hello"])
    stop = {"api_id": STOP, "parameter": {}}
    sends = [json.loads(line) for line in stdout.splitlines() if line.startswith('{"sent"')]
    sequences = [[stop]]
    for i, sent in enumerate(sends):
        api, parameter = sport_call(sent["sent"], cfg)
        if i and sent["t"] - sends[i - 1]["t"] > WATCHDOG_S - 0.02:
            sequences += [[*seq, stop] for seq in sequences]
        sequences = [[*seq, {"api_id": api, "parameter": parameter}] for seq in sequences]
    return [[api for api, _ in collapsed([*seq, stop])] for seq in sequences]


def test_command_sequence_limits_and_watchdog_over_dds(standin, parked_client):
    no_go2 = client("connect", domain=DOMAIN + 30)  # meanwhile: a domain with no Go2 on it
    proc = client("sequence")
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err[-3000:]
    t = marks(out)
    calls = standin.calls_since(t["connected"] - 5.0)
    seq = collapsed(calls)
    expected = expected_api_sequences(out)
    assert [STOP, MOVE, MOVE, HELLO, STOP, MOVE, STOP] in expected  # the client's sequence, without a stall
    assert [api for api, _ in seq] in expected, (seq, expected)
    moves = [p for api, p in seq if api == MOVE]
    assert moves[0] == pytest.approx({"x": 0.3, "y": 0.0, "z": 0.0})
    assert moves[1] == pytest.approx({"x": 0.5, "y": -0.3, "z": 0.8})  # clamped by the default limits
    assert moves[2] == pytest.approx({"x": 0.2, "y": 0.1, "z": -0.3})
    assert all(p == {} for api, p in seq if api != MOVE)
    # Move is re-sent at control_hz (20 Hz) while the policy sends at 10 Hz: ~6 over the 0.3 s of 0.3 m/s
    first = [c for c in calls if c["api_id"] == MOVE and c["parameter"]["x"] == pytest.approx(0.3)]
    assert 4 <= len(first) <= 9
    # the watchdog: StopMove within watchdog_s (+ one sender period + slack) of the last command, then nothing
    # until disconnect; the stand-in was left standing still
    after = [c for c in calls if c["t"] > t["silent"]]
    stops = [i for i, c in enumerate(after) if c["api_id"] == STOP]
    assert stops and after[stops[0]]["t"] - t["silent"] < WATCHDOG_S + 0.05 + 0.25, after
    assert after[stops[0]]["t"] < t["disconnect"] and all(c["api_id"] == STOP for c in after[stops[0]:])
    assert standin.velocity == (0.0, 0.0, 0.0)

    out, err = no_go2.communicate(timeout=300)
    assert no_go2.returncode != 0
    assert "ConnectionError: no Unitree Go2 answered the sport API on DDS domain" in err
    assert "SDK code 3102" in err and "--robot.network_interface" in err


def test_killing_the_client_mid_episode_leaves_the_go2_stopped(standin, parked_client):
    proc = parked_client
    proc.stdin.write("go\n")
    proc.stdin.flush()
    line = ""
    while not line.startswith('{"mark": "connected"'):  # other stdout lines: the SDK's prints
        line = proc.stdout.readline()
        if not line:  # the client ended before connecting
            raise AssertionError(proc.communicate(timeout=30)[1][-3000:])
    time.sleep(0.5)
    assert standin.velocity == pytest.approx((0.4, 0.0, 0.0))
    t_kill = time.time()
    proc.send_signal(signal.SIGTERM)  # (Ctrl-C unwinds the same `with` block, as the exception test's does)
    proc.communicate(timeout=30)
    after = standin.calls_since(t_kill)
    assert after and after[-1]["api_id"] == STOP and after[-1]["t"] - t_kill < 1.0, after
    time.sleep(0.3)
    assert standin.calls_since(after[-1]["t"] + 1e-6) == [] and standin.velocity == (0.0, 0.0, 0.0)


def test_legged_state_front_camera_and_stop_on_exception_in_process(standin, tmp_path):
    cfg = UnitreeGo2Config(domain_id=DOMAIN, network_interface="lo", timeout_s=2.0, calibration_dir=tmp_path,
                           front_camera=True, front_camera_width=64, front_camera_height=48)
    robot = make_robot_from_config(cfg)
    assert isinstance(robot, UnitreeGo2)
    assert hw_to_dataset_features(robot.observation_features, "observation")["observation.images.rgb"]["shape"] == (48, 64, 3)
    assert hw_to_dataset_features(robot.action_features, "action")["action"]["names"] == list(ACTION_NAMES)
    assert hw_to_dataset_features(robot.observation_features, "observation")["observation.state"]["names"] == list(STATE_NAMES)
    t0 = time.time()
    with pytest.raises(RuntimeError, match="policy crashed"), robot:
        measured = []
        for k in range(30):  # 3 s at 10 Hz: the simulated legs reach the command
            robot.send_action(vector_to_action([0.4, 0.0, 0.3, ID("move")]))
            time.sleep(0.1)
            if k >= 20:
                obs = robot.get_observation()
                measured.append([obs[n] for n in ("vx", "vy", "wz")])
        raise RuntimeError("policy crashed")
    assert np.mean(measured, axis=0) == pytest.approx([0.4, 0.0, 0.3], abs=0.15), measured
    assert 0.2 < obs["body_height"] < 0.4 and obs["carrying"] == 0.0
    # the front camera: the legged sim's egocentric render, JPEG over videohub (floor and sky differ)
    assert obs["rgb"].shape == (48, 64, 3) and obs["rgb"].dtype == np.uint8 and obs["rgb"].std() > 5
    assert standin.calls_since(t0)[-1]["api_id"] == STOP and not robot.is_connected


def test_a_stop_move_answered_too_late_is_sent_again(standin, tmp_path):
    """A slow link: the first two StopMoves are answered after the client's timeout (SDK code 3104); connect
    and disconnect each send one again, and the Go2 ends stopped."""
    cfg = UnitreeGo2Config(domain_id=DOMAIN, network_interface="lo", timeout_s=0.5, calibration_dir=tmp_path)
    robot = make_robot_from_config(cfg)
    t0 = time.time()
    standin.delay_answers(0.7)
    robot.connect()
    assert robot.is_connected and list(robot.calls)[:2] == [("StopMove", ()), ("StopMove", ())]
    robot.send_action(vector_to_action([0.2, 0.0, 0.0, ID("move")]))
    time.sleep(0.2)
    standin.delay_answers(0.7)
    robot.disconnect()
    assert list(robot.calls)[-2:] == [("StopMove", ()), ("StopMove", ())] and not robot.is_connected
    calls = collapsed(standin.calls_since(t0))
    assert [api for api, _ in calls] == [STOP, MOVE, STOP], calls  # repeats merged: each StopMove arrived twice
    assert sum(c["api_id"] == STOP for c in standin.calls_since(t0)) >= 4 and standin.velocity == (0.0, 0.0, 0.0)


def test_dry_run_sends_nothing(standin, tmp_path):
    cfg = UnitreeGo2Config(domain_id=DOMAIN, network_interface="lo", dry_run=True, calibration_dir=tmp_path)
    t0 = time.time()
    with UnitreeGo2(cfg) as robot:
        robot.send_action(vector_to_action([0.2, 0.0, 0.0, ID("move")]))
        robot.send_action(vector_to_action([0.0, 0.0, 0.0, ID("dance")]))
        robot.send_action(vector_to_action([0.0, 0.0, 0.0, ID("stop")]))
    assert [m for m, _ in robot.calls] == ["StopMove", "Move", "Dance1", "StopMove", "StopMove"]
    time.sleep(0.1)
    assert standin.calls_since(t0) == []


@pytest.mark.parametrize("field, value, message", [
    ("max_vx", 3.0, "max_vx=3.0 must be within"), ("crawl", "lower", "crawl='lower' is not one of"),
    ("allowed_gestures", ["flip"], "allowed_gestures has ['flip']"), ("domain_id", 300, "domain_id=300"),
])
def test_config_refuses_bad_settings(field, value, message):
    with pytest.raises(ValueError, match=message.replace("[", r"\[").replace("]", r"\]").replace(".", r"\.")):
        UnitreeGo2Config(**{field: value})
