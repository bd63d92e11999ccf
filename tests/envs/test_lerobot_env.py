"""The envs through LeRobot's own factory, preprocess and env processor, and through gymnasium."""

import gymnasium as gym
import numpy as np
import pytest
import torch
from lerobot.envs.factory import make_env, make_env_config, make_env_pre_post_processors
from lerobot.envs.utils import env_to_policy_features, preprocess_observation

import lerobot_mobilevla.envs  # noqa: F401  (registers)


def test_gym_ids_registered():
    env = gym.make("MobileVLA/Quard-v0", task="crawl", image_size=32)
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    assert env.unwrapped.task_description.startswith("crawl under the bar")
    env.close()
    env = gym.make("MobileVLA/VLN-v0", image_size=32)
    obs, _ = env.reset(seed=0)
    assert obs["depth"].shape == (32, 32, 1)
    env.close()


def test_policy_features_match_the_dataset_keys():
    cfg = make_env_config("mobilevla_quard", task="go_avoid", image_size=48, num_points=64)
    feats = env_to_policy_features(cfg)
    assert feats["observation.images.rgb"].shape == (3, 48, 48)
    assert feats["observation.images.depth"].shape == (1, 48, 48)
    assert feats["observation.points"].shape == (64, 3)
    assert feats["observation.state"].shape == (5,)
    assert feats["action"].shape == (4,)
    rgb_only = env_to_policy_features(make_env_config("mobilevla_vln", use_depth=False, use_points=False))
    assert set(rgb_only) == {"observation.images.rgb", "observation.state", "action"}


def test_bad_env_config_values():
    with pytest.raises(ValueError, match="valid tasks"):
        make_env_config("mobilevla_quard", task="swim")
    with pytest.raises(ValueError, match="depth_unit"):
        make_env_config("mobilevla_quard", depth_unit="cm")
    with pytest.raises(ValueError, match="one task"):
        make_env_config("mobilevla_vln", task="go_to")


@pytest.mark.parametrize("unit,scale", [("mm", 1000.0), ("m", 1.0)])
def test_observations_reach_a_policy_in_dataset_units(unit, scale):
    cfg = make_env_config("mobilevla_quard", task="go_to", image_size=32, depth_unit=unit, episode_length=3)
    vec = make_env(cfg, n_envs=2)["mobilevla_quard"][0]
    raw, _ = vec.reset(seed=[0, 1])
    obs = preprocess_observation(raw)
    obs["task"] = list(vec.call("task_description"))
    pre, _ = make_env_pre_post_processors(cfg, None)
    obs = pre(obs)
    assert obs["observation.images.rgb"].shape == (2, 3, 32, 32)
    depth = obs["observation.images.depth"]
    assert depth.shape == (2, 1, 32, 32) and depth.dtype == torch.float32
    np.testing.assert_allclose(depth[0, 0].numpy(), raw["depth"][0, :, :, 0] * scale, rtol=1e-6)
    assert obs["observation.points"].shape == (2, 256, 3) and obs["observation.state"].shape == (2, 5)
    assert all(t.startswith("go to the") for t in obs["task"])
    assert vec.call("_max_episode_steps") == (3, 3)
    for _ in range(3):
        _, _, term, trunc, info = vec.step(np.zeros((2, 4), dtype=np.float32))
    assert trunc.all() and "is_success" in info
    vec.close()
