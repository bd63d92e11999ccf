"""Our robot action processor step drives LeKiwi's base through LeRobot's real `LeKiwiClient`, over ZMQ to a
stand-in host on 127.0.0.1 that records what arrives: theta.vel in deg/s, a stop as zeros, an out-of-limit
command clamped to the project's limits, a non-finite one as a stop, gestures stopping the base, crawl
driven as move; the client's observation is RGB only."""

from __future__ import annotations

import logging
import math
from pathlib import Path

import pytest

from lerobot_mobilevla.cot import DEFAULT_ACTIONS, VelocityLimits
from lerobot_mobilevla.robots.sim_robot import vector_to_action

pytest.importorskip("zmq", reason="the [lekiwi] extra (pyzmq) is not installed")
from lekiwi_standin import StandInLeKiwiHost  # noqa: E402
from rgb_checkpoint import rgb_only_checkpoint  # noqa: E402

REPO = Path(__file__).resolve().parents[2]


def command(vx, vy, wz, label):
    return vector_to_action([vx, vy, wz, DEFAULT_ACTIONS.index(label)])


def test_commands_reach_lekiwi_base_converted_limited_and_stopped(tmp_path, caplog):
    from lerobot.cameras.opencv import OpenCVCameraConfig
    from lerobot.robots import make_robot_from_config
    from lerobot.robots.lekiwi import LeKiwiClientConfig

    from lerobot_mobilevla.deploy.lekiwi import make_lekiwi_action_processor

    lim = VelocityLimits()
    sent = [
        (command(0.3, -0.1, 0.5, "move"), {"x.vel": 0.3, "y.vel": -0.1, "theta.vel": math.degrees(0.5)}),
        (command(0.4, 0.2, -0.7, "stop"), {"x.vel": 0.0, "y.vel": 0.0, "theta.vel": 0.0}),
        (command(5.0, -3.0, 9.0, "move"), {"x.vel": lim.vx, "y.vel": -lim.vy, "theta.vel": math.degrees(lim.wz)}),
        (command(float("nan"), 0.1, 0.1, "move"), {"x.vel": 0.0, "y.vel": 0.0, "theta.vel": 0.0}),
        (command(0.2, 0.0, 0.3, "hello"), {"x.vel": 0.0, "y.vel": 0.0, "theta.vel": 0.0}),
        (command(0.2, 0.0, 0.3, "crawl"), {"x.vel": 0.2, "y.vel": 0.0, "theta.vel": math.degrees(0.3)}),
    ]
    with StandInLeKiwiHost({"front": (48, 64)}) as host:
        config = LeKiwiClientConfig(remote_ip="127.0.0.1", port_zmq_cmd=host.port_cmd,
                                    port_zmq_observations=host.port_observations, calibration_dir=tmp_path,
                                    cameras={"front": OpenCVCameraConfig(index_or_path=0, width=64, height=48, fps=30)})
        robot = make_robot_from_config(config)
        robot.connect()
        try:
            processor = make_lekiwi_action_processor()
            observation = robot.get_observation()
            assert observation["front"].shape == (48, 64, 3)  # RGB only: what the policy gets on LeKiwi
            with caplog.at_level(logging.WARNING, logger="lerobot_mobilevla.deploy.lekiwi"):
                for i, (action, _) in enumerate(sent):
                    robot.send_action(processor((action, observation)))
                    host.wait_for(i + 1)  # the command socket conflates: one at a time
        finally:
            robot.disconnect()
    assert len(host.received) == len(sent)
    for got, (_, expected) in zip(host.received, sent, strict=False):
        assert set(got) == {"x.vel", "y.vel", "theta.vel"}  # the base keys only: the arm is not commanded
        assert got == pytest.approx(expected, abs=1e-6)
    assert "LeKiwi has no 'hello': its base stops for it" in caplog.messages
    assert "LeKiwi has no crawl posture: 'crawl' drives its velocities as 'move'" in caplog.messages


def drive_args(host, checkpoint, duration):
    return ["lekiwi_drive", "--robot.type=lekiwi_client", "--robot.remote_ip=127.0.0.1",
            f"--robot.port_zmq_cmd={host.port_cmd}", f"--robot.port_zmq_observations={host.port_observations}",
            '--robot.cameras={"front": {"type": "opencv", "index_or_path": 0, "width": 64, "height": 48, "fps": 30}}',
            f"--policy.path={checkpoint}", "--task=go to the red chair", "--fps=10", f"--duration={duration}",
            '--rename_map={"observation.images.front": "observation.images.rgb"}']


def test_lekiwi_drive_runs_an_rgb_only_policy_and_refuses_a_depth_one_before_moving(tmp_path, monkeypatch, caplog):
    from lerobot_mobilevla.deploy import lekiwi_drive

    checkpoint = rgb_only_checkpoint(tmp_path / "rgb_only")
    with StandInLeKiwiHost({"front": (48, 64)}) as host:
        monkeypatch.setattr("sys.argv", drive_args(host, checkpoint, 1.0))
        with caplog.at_level(logging.INFO):
            lekiwi_drive.main()
        received = host.wait_for(1)
    assert received and all(set(r) == {"x.vel", "y.vel", "theta.vel"} for r in received)
    assert received[-1] == {"x.vel": 0.0, "y.vel": 0.0, "theta.vel": 0.0}  # the base is stopped at the end
    assert any(m.startswith("mobilevla_r1 decision: episode 0 frame 0 -> ") for m in caplog.messages)

    depth_checkpoint = REPO / "checkpoints" / "tiny_scenes_stop_sft"
    with StandInLeKiwiHost({"front": (48, 64)}) as host:
        monkeypatch.setattr("sys.argv", drive_args(host, depth_checkpoint, 1.0))
        with pytest.raises(KeyError, match=r"no 'observation.images.depth', a camera this checkpoint needs"):
            lekiwi_drive.main()
        assert host.wait_for(1, timeout_s=0.5) == []  # nothing reached the robot
