"""The body and the world: real MuJoCo stepping, collisions, crawl, unload, camera geometry, bad input."""

import numpy as np
import pytest

from lerobot_mobilevla.envs import CameraSpec, Layout, MobileVLAWorld, Prop, WorldConfig


@pytest.fixture(scope="module")
def world():
    w = MobileVLAWorld(WorldConfig(camera=CameraSpec(width=64, height=64)))
    yield w
    w.close()


def wall_layout(x=3.0, with_ball=False, bar=False):
    props = [Prop("wall", "box", (x, 0.0, 0.5), (0.1, 2.0, 0.5), (0.8, 0.2, 0.2, 1))]
    if bar:
        props = [Prop("bar", "box", (x, 0.0, 0.36), (0.04, 1.0, 0.04), (0.2, 0.2, 0.8, 1), crawlable=True)]
    return Layout((-5, 5, -5, 5), props, (0.0, 0.0, 0.0), with_ball=with_ball)


def test_velocity_tracking_with_first_order_lag(world):
    world.load(wall_layout(x=4.5))
    obs = world.step([0.8, 0.0, 0.0, 0])
    first = obs["state"][0]
    assert 0.2 < first < 0.6  # lag 0.2 s: 1 - exp(-0.5) = 0.39 of the command after 0.1 s
    for _ in range(9):
        obs = world.step([0.8, 0.0, 0.0, 0])
    assert obs["state"][0] == pytest.approx(0.8, abs=0.03)
    assert 0.55 < world.pose[0] < 0.8  # about 0.8 m/s for 1 s minus the lag
    world.load(wall_layout(x=4.5))
    for _ in range(10):
        world.step([0.0, 0.0, 1.0, 0])
    assert 0.6 < world.pose[2] < 1.0


def test_walls_stop_the_body(world):
    world.load(wall_layout(x=1.2))
    for _ in range(30):
        world.step([1.0, 0.0, 0.0, 0])
    # the wall's face is at x = 1.1; the body's front is 0.35 m ahead of its centre
    assert world.pose[0] == pytest.approx(1.1 - 0.35, abs=0.03)
    assert "wall" in world.touched


def test_crawl_lowers_the_body_under_a_bar(world):
    world.load(wall_layout(x=1.5, bar=True))
    for _ in range(30):
        world.step([0.6, 0.0, 0.0, 0])  # standing: the bar (bottom at 0.32 m) blocks the 0.40 m body
    assert world.pose[0] < 1.5 and "bar" in world.touched
    world.load(wall_layout(x=1.5, bar=True))
    for _ in range(40):
        obs = world.step([0.6, 0.0, 0.0, 2])  # crawl
    assert obs["state"][3] == pytest.approx(0.26, abs=0.01)
    assert world.pose[0] > 2.0 and "bar" not in world.touched


def test_unload_tips_the_ball_off_the_back(world):
    world.load(wall_layout(x=4.5, with_ball=True))
    for _ in range(5):
        obs = world.step([0.3, 0.0, 0.0, 0])
    assert obs["state"][4] == 1.0 and world.ball_position[2] > 0.4
    world.step([0.0, 0.0, 0.0, 3])  # unload
    for _ in range(10):
        obs = world.step([0.0, 0.0, 0.0, 0])
    ball = world.ball_position
    assert obs["state"][4] == 0.0
    assert ball[2] < 0.1 and ball[0] < world.pose[0] - 0.3  # on the floor, behind the body


def test_bad_commands_never_reach_the_physics(world):
    world.load(wall_layout(x=4.5))
    for bad in ([np.nan, 0, 0, 0], [np.inf, 1, 1, 0], [0.5, 0.0], "forward", [0.5, 0, 0, 99]):
        world.step(bad)
        assert np.all(np.isfinite(world.data.qpos)) and np.all(np.isfinite(world.data.qvel))
        assert world.command[3] == 1.0  # stop
    world.step([50.0, -50.0, 99.0, 0])
    np.testing.assert_allclose(world.command[:3], [1.0, -0.5, 1.5])  # clamped to VelocityLimits


def test_camera_depth_points_and_intrinsics(world):
    obs = world.load(wall_layout(x=3.0))
    intr = world.intrinsics
    assert intr == pytest.approx({"fx": 32.0, "fy": 32.0, "cx": 31.5, "cy": 31.5, "width": 64.0, "height": 64.0})
    rgb, depth, points = obs["rgb"], obs["depth"], obs["points"]
    assert rgb.shape == (64, 64, 3) and rgb.dtype == np.uint8 and depth.shape == (64, 64)
    # the wall face is at x = 2.9; the camera is 0.33 m ahead of the body centre
    assert depth[32, 32] == pytest.approx(2.9 - 0.33, abs=0.02)
    assert points.shape == (256, 3) and points.dtype == np.float32
    on_wall = points[points[:, 2] > 0.15]
    assert np.allclose(on_wall[:, 0], 2.9, atol=0.03)  # robot frame x: the wall
    assert np.all(np.abs(on_wall[:, 1]) <= 2.0 + 1e-3)
    floor = points[(points[:, 2] <= 0.15) & (points[:, 0] < 2.8)]
    assert floor.size and np.allclose(floor[:, 2], 0.0, atol=0.04)  # robot frame z: height above the ground
    # the wall is red: the centre pixel is
    assert rgb[32, 32, 0] > rgb[32, 32, 1] + 40


def test_stepping_is_deterministic():
    a = MobileVLAWorld(WorldConfig(camera=CameraSpec(width=32, height=32)))
    b = MobileVLAWorld(WorldConfig(camera=CameraSpec(width=32, height=32)))
    oa, ob = a.load(wall_layout(with_ball=True)), b.load(wall_layout(with_ball=True))
    for cmd in ([0.5, 0.1, 0.3, 0], [0.5, 0.0, -0.3, 2], [0, 0, 0, 3], [0.2, 0, 0, 0]):
        oa, ob = a.step(cmd), b.step(cmd)
    for key in oa:
        np.testing.assert_array_equal(oa[key], ob[key])
    a.close(), b.close()


def test_config_errors_are_clear():
    with pytest.raises(ValueError, match="backend"):
        WorldConfig(backend="isaac")
    with pytest.raises(ValueError, match="fps=7 must divide"):
        WorldConfig(backend="go2", fps=7)
    with pytest.raises(ValueError, match="fovy"):
        CameraSpec(fovy_deg=200)
    with pytest.raises(RuntimeError, match="load"):
        MobileVLAWorld().step([0, 0, 0, 0])


def test_snapshot_of_another_layout_is_refused(world):
    world.load(wall_layout(with_ball=True))
    snap = world.step([0.5, 0.0, 0.0, 0]) and world.snapshot()
    world.load(wall_layout())
    with pytest.raises(ValueError, match="does not fit the loaded layout"):
        world.restore(snap)
