"""The `mobilevla_sim` robot and its teleoperators in-process: features as lerobot-record turns them into
dataset features, real MuJoCo steps, `safe_command` on every command, scene changes, the scripted
expert solving a task through the teleoperator interface, and the keyboard's key map and failure."""

from __future__ import annotations

import time

import numpy as np
import pytest
from lerobot.robots.utils import make_robot_from_config
from lerobot.teleoperators.utils import make_teleoperator_from_config
from lerobot.utils.feature_utils import hw_to_dataset_features

from lerobot_mobilevla.cot import DEFAULT_ACTIONS, DEFAULT_LIMITS
from lerobot_mobilevla.envs.world import STATE_NAMES
from lerobot_mobilevla.robots import (
    MobileVLAKeyboardTeleop,
    MobileVLAKeyboardTeleopConfig,
    MobileVLAScriptedTeleop,
    MobileVLAScriptedTeleopConfig,
    MobileVLASimRobot,
    MobileVLASimRobotConfig,
    keys_to_action,
)
from lerobot_mobilevla.robots.instruction import scene_instruction
from lerobot_mobilevla.robots.sim_robot import ACTION_NAMES
from lerobot_mobilevla.robots.teleop_keyboard import KEYS, RECORD_CONTROL_KEYS, keyboard_unavailable_reason

MOVE, STOP = DEFAULT_ACTIONS.index("move"), DEFAULT_ACTIONS.index("stop")


def command(vx=0.0, vy=0.0, wz=0.0, action=MOVE) -> dict:
    return dict(zip(ACTION_NAMES, (vx, vy, wz, action), strict=True))


@pytest.fixture
def robot(tmp_path):
    cfg = MobileVLASimRobotConfig(task="go_to", seed=3, image_size=32, calibration_dir=tmp_path)
    bot = make_robot_from_config(cfg)
    bot.connect()
    yield bot
    if bot.is_connected:
        bot.disconnect()


def test_features_become_the_dataset_contract(tmp_path):
    bot = MobileVLASimRobot(MobileVLASimRobotConfig(image_size=48, calibration_dir=tmp_path))
    obs = hw_to_dataset_features(bot.observation_features, "observation")
    act = hw_to_dataset_features(bot.action_features, "action")
    assert obs["observation.images.rgb"]["shape"] == (48, 48, 3)
    assert obs["observation.images.depth"]["shape"] == (48, 48, 1)
    assert obs["observation.images.depth"]["info"]["is_depth_map"] is True
    assert obs["observation.images.rgb"]["info"]["is_depth_map"] is False
    assert obs["observation.state"]["names"] == list(STATE_NAMES)
    assert act["action"]["names"] == ["x.vel", "y.vel", "theta.vel", "action_id.pos"] and act["action"]["shape"] == (4,)
    assert not bot.is_connected and len(bot.cameras) == 1


def test_factories_build_the_registered_devices(tmp_path):
    assert isinstance(make_robot_from_config(MobileVLASimRobotConfig(calibration_dir=tmp_path)), MobileVLASimRobot)
    assert isinstance(make_teleoperator_from_config(MobileVLAScriptedTeleopConfig(calibration_dir=tmp_path)), MobileVLAScriptedTeleop)
    assert isinstance(make_teleoperator_from_config(MobileVLAKeyboardTeleopConfig(calibration_dir=tmp_path)), MobileVLAKeyboardTeleop)


def test_observation_and_real_steps_move_the_body(robot):
    obs = robot.get_observation()
    assert set(obs) == {*STATE_NAMES, "rgb", "depth"}
    assert obs["rgb"].shape == (32, 32, 3) and obs["rgb"].dtype == np.uint8
    assert obs["depth"].shape == (32, 32, 1) and obs["depth"].dtype == np.uint16  # millimetres, as RealSense
    assert obs["depth"].min() > 0 and obs["depth"].max() <= 10_000
    world_depth_m = robot.world.last_observation["depth"]
    assert np.abs(obs["depth"][..., 0] / 1000.0 - world_depth_m).max() <= 0.0006
    start = robot.world.pose.copy()
    for _ in range(10):
        sent = robot.send_action(command(vx=0.6))
    obs = robot.get_observation()
    yaw = start[2]
    moved = robot.world.pose[:2] - start[:2]
    forward = moved @ np.array([np.cos(yaw), np.sin(yaw)])
    assert 0.3 < forward < 0.65, forward  # 1 s at up to 0.6 m/s with a first-order lag
    assert obs["vx"] > 0.3 and sent == pytest.approx(command(vx=0.6))
    assert robot.instruction == scene_instruction("go_to", 3)


def test_every_command_passes_safe_command(robot):
    sent = robot.send_action(command(vx=5.0, vy=-3.0, wz=9.0))
    lim = DEFAULT_LIMITS
    assert (sent["x.vel"], sent["y.vel"], sent["theta.vel"]) == (lim.vx, -lim.vy, lim.wz)
    pose = robot.world.pose.copy()
    sent = robot.send_action(command(vx=float("nan")))  # non-finite -> stop: the scene ends, nothing moves
    assert sent == command(action=STOP) and robot.scene_ended
    assert np.all(np.isfinite(robot.world.pose)) and np.allclose(robot.world.pose, pose, atol=0.2)


@pytest.mark.parametrize("bad", [{"action_id.pos": 99.0}, {"action_id.pos": "fast"}, {"x.vel": None}])
def test_unknown_or_malformed_values_become_stop(robot, bad):
    assert robot.send_action({**command(vx=0.5), **bad}) == command(action=STOP)


def test_missing_action_key_names_the_expected_keys(robot):
    with pytest.raises(KeyError, match=r"misses \['theta.vel', 'action_id.pos'\].*expected keys"):
        robot.send_action({"x.vel": 0.1, "y.vel": 0.0})


def test_after_stop_the_robot_holds_still(robot):
    robot.send_action(command(action=STOP))
    pose = robot.world.pose.copy()
    first = robot.get_observation()
    assert robot.send_action(command(vx=1.0)) == command(action=STOP)
    assert np.array_equal(robot.world.pose, pose)
    assert np.array_equal(robot.get_observation()["rgb"], first["rgb"])
    assert robot.last_info["is_success"] is False


def test_next_scene_starts_after_episode_time(tmp_path):
    cfg = MobileVLASimRobotConfig(task="go_to", seed=0, image_size=32, episode_time_s=0.05,
                                  new_scene_each_episode=True, calibration_dir=tmp_path)
    bot = MobileVLASimRobot(cfg)
    bot.connect()
    try:
        bot.get_observation()  # starts the clock
        start = bot.world.pose.copy()
        for _ in range(3):
            bot.send_action(command(vx=0.5))
        time.sleep(0.06)
        bot.get_observation()
        assert bot.scene_index == 1 and not bot.scene_ended
        assert bot.episode.seed == 1 and bot.instruction == scene_instruction("go_to", 1)
        assert not np.allclose(bot.world.pose, start)  # another layout, at its own start pose
    finally:
        bot.disconnect()


def test_scripted_teleop_solves_go_to(robot):
    teleop = MobileVLAScriptedTeleop(MobileVLAScriptedTeleopConfig(calibration_dir=robot.calibration_dir))
    teleop.connect()
    for _ in range(400):
        robot.get_observation()
        action = teleop.get_action()
        assert set(action) == set(ACTION_NAMES)
        robot.send_action(action)
        if robot.scene_ended:
            break
    assert robot.scene_ended and robot.last_info["is_success"] is True
    assert action["action_id.pos"] == STOP
    teleop.disconnect()


def test_scripted_teleop_without_a_robot_says_what_it_needs(tmp_path):
    for robot_id, message in ((None, "--robot.type=mobilevla_sim robot of the same process"), ("nope", "--robot.id='nope'")):
        teleop = MobileVLAScriptedTeleop(MobileVLAScriptedTeleopConfig(robot_id=robot_id, calibration_dir=tmp_path))
        teleop.connect()
        with pytest.raises(RuntimeError, match=message):
            teleop.get_action()


def test_bad_config_values_are_refused():
    with pytest.raises(ValueError, match="valid: distinguish, go_to, go_avoid, go_through, crawl, unload, vln"):
        MobileVLASimRobotConfig(task="fly")
    with pytest.raises(ValueError, match="image_size"):
        MobileVLASimRobotConfig(image_size=4)
    with pytest.raises(ValueError, match=r"turn_rate=3.0 must be within \(0, 1.5\]"):
        MobileVLAKeyboardTeleopConfig(turn_rate=3.0)


def test_keyboard_keys_map_to_commands_and_avoid_record_controls():
    cfg = MobileVLAKeyboardTeleopConfig(linear_speed=0.5, lateral_speed=0.3, turn_rate=0.8)
    assert KEYS.isdisjoint(RECORD_CONTROL_KEYS) and KEYS.isdisjoint({k.upper() for k in RECORD_CONTROL_KEYS})
    assert keys_to_action(set(), cfg) == command()
    assert keys_to_action({"w", "a", "j"}, cfg) == command(0.5, 0.3, 0.8)
    assert keys_to_action({"s", "d", "l"}, cfg) == command(-0.5, -0.3, -0.8)
    assert keys_to_action({"w", "s"}, cfg) == command()  # opposite keys cancel
    assert keys_to_action({"W", "c"}, cfg) == command(0.5, action=DEFAULT_ACTIONS.index("crawl"))
    assert keys_to_action({"u", "w"}, cfg) == command(action=DEFAULT_ACTIONS.index("unload"))
    assert keys_to_action({"3", "2"}, cfg) == command(action=DEFAULT_ACTIONS.index("stretch"))
    assert keys_to_action({"space", "1", "w"}, cfg) == command(action=STOP)
    assert keys_to_action({"n", "q", "r"}, cfg) == command()  # lerobot-record's keys do nothing here


def test_keyboard_without_a_usable_keyboard_fails_clearly(tmp_path, monkeypatch):
    assert "pynput is not installed" in keyboard_unavailable_reason({"DISPLAY": ":0"}, "Linux", pynput_installed=False)
    assert "DISPLAY is not set" in keyboard_unavailable_reason({}, "Linux", pynput_installed=True)
    assert "Wayland" in keyboard_unavailable_reason({"DISPLAY": ":0", "WAYLAND_DISPLAY": "wayland-0"}, "Linux", True)
    assert keyboard_unavailable_reason({"DISPLAY": ":0"}, "Linux", pynput_installed=True) is None
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    teleop = MobileVLAKeyboardTeleop(MobileVLAKeyboardTeleopConfig(calibration_dir=tmp_path))
    with pytest.raises(RuntimeError, match="mobilevla_keyboard cannot read the keyboard: .*mobilevla_scripted"):
        teleop.connect()
    assert not teleop.is_connected
