"""What a deployed policy is given and what it shows, in-process with the shipped checkpoint trained on a
dataset's point cloud: depth reaches it in millimetres from the sim robot (LeRobot's own inference frame)
and from the env (its processor) and becomes the same cloud; a robot without a camera the checkpoint needs
gets one error naming it and the expected features; each decision's reasoning is a log line, a rerun
TextLog and a JSONL line; datasets with the old action names are renamed by the migration command and
refused with that command by the merge."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest
import torch

from lerobot_mobilevla.robots.sim_robot import ACTION_NAMES, LEGACY_ACTION_NAMES

REPO = Path(__file__).resolve().parents[2]
CHECKPOINT = REPO / "checkpoints" / "tiny_scenes_stop_sft"
TASK = "go to the yellow cylinder"


@pytest.fixture(scope="module")
def deployed():
    """The shipped checkpoint with its saved processors (their depth step was saved with make_points=false)."""
    from lerobot.policies import make_pre_post_processors

    from lerobot_mobilevla.policy.modeling_mobilevla_r1 import MobileVLAR1Policy

    policy = MobileVLAR1Policy.from_pretrained(str(CHECKPOINT))
    assert policy.config.has_points_input  # trained on the dataset's observation.points
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(CHECKPOINT))
    return policy, pre, post


@pytest.fixture
def sim_robot(tmp_path):
    from lerobot_mobilevla.robots import MobileVLASimRobot, MobileVLASimRobotConfig

    robot = MobileVLASimRobot(MobileVLASimRobotConfig(task="go_to", seed=0, image_size=64, calibration_dir=tmp_path))
    robot.connect()
    yield robot
    robot.disconnect()


def robot_batch(robot, keys=("rgb", "depth")) -> dict:
    """A robot observation the way lerobot-rollout hands it to the policy (build_dataset_frame, then
    prepare_observation_for_inference)."""
    from lerobot.policies.utils import prepare_observation_for_inference
    from lerobot.utils.feature_utils import build_dataset_frame, hw_to_dataset_features

    features = {k: v for k, v in robot.observation_features.items() if k in keys}
    frame = build_dataset_frame(hw_to_dataset_features(features, "observation"), robot.get_observation(), "observation")
    return prepare_observation_for_inference(frame, torch.device("cpu"), TASK, robot.name)


def test_depth_from_robot_and_env_reaches_the_policy_in_one_unit_and_gives_the_same_cloud(deployed, sim_robot):
    from lerobot.envs.utils import preprocess_observation

    from lerobot_mobilevla.envs.configs import MobileVLAQuardEnvConfig
    from lerobot_mobilevla.envs.gym_env import MobileVLAEnv

    _, pre, _ = deployed
    from_robot = pre(robot_batch(sim_robot))
    assert from_robot["observation.points"].shape == (1, 256, 3)  # made from depth: the robot gives no cloud
    truth_m = torch.from_numpy(sim_robot.world.last_observation["depth"]).float()
    assert torch.allclose(from_robot["observation.images.depth"][0, 0], truth_m, atol=6e-4)  # mm -> m, 1 mm steps

    env = MobileVLAEnv(task="go_to", image_size=64, num_points=256)
    obs, _ = env.reset(seed=0)
    env_processor, _ = MobileVLAQuardEnvConfig(task="go_to", image_size=64).get_env_processors()
    batch = env_processor(preprocess_observation({k: v[None] if not isinstance(v, dict) else {c: i[None] for c, i in v.items()}
                                                  for k, v in obs.items() if k != "points"}))
    from_env = pre({**batch, "task": [TASK]})
    env.close()
    assert torch.allclose(from_env["observation.images.depth"], from_robot["observation.images.depth"], atol=6e-4)
    # the same cloud up to 1 mm depth steps (farthest point sampling may pick other, nearby points)
    gaps = torch.cdist(from_env["observation.points"][0], from_robot["observation.points"][0]).min(dim=1).values
    assert float(gaps.mean()) < 0.05, float(gaps.mean())


def test_a_robot_without_a_needed_camera_gets_one_error_naming_it(deployed, sim_robot):
    policy, pre, _ = deployed
    batch = pre(robot_batch(sim_robot, keys=("rgb",)))  # an RGB-only robot (LeKiwi's cameras)
    policy.reset()
    with pytest.raises(KeyError, match=r"no 'observation.images.depth', a camera this checkpoint needs.*"
                                       r"'observation.images.rgb': \(3, 64, 64\).*'observation.images.depth'"):
        policy.select_action(batch)


def test_each_decision_is_a_log_line_a_rerun_textlog_and_a_jsonl_line(deployed, sim_robot, tmp_path, caplog):
    import rerun as rr
    from rerun.recording import load_recording

    from lerobot_mobilevla.policy.decision_log import REASONING_ENTITY, DecisionLog

    policy, pre, _ = deployed
    rrd = tmp_path / "display.rrd"
    rr.init("mobilevla_test")  # what lerobot-rollout --display_data=true does (it spawns a viewer; we save)
    rr.save(str(rrd))
    policy.decision_log = DecisionLog(str(tmp_path / "meta" / "reasoning.jsonl"))
    policy.config.n_action_steps = 2  # frame 0 decides, frame 1 holds
    try:
        with caplog.at_level(logging.INFO, logger="lerobot_mobilevla.policy.decisions"):
            for frames in (2, 1):  # two episodes
                policy.reset()
                for _ in range(frames):
                    policy.select_action(pre(robot_batch(sim_robot)))
        rr.get_data_recording().flush()
    finally:
        rr.disconnect()
        policy.decision_log, policy.config.n_action_steps = DecisionLog(None), 1
    records = [json.loads(line) for line in (tmp_path / "meta" / "reasoning.jsonl").read_text().splitlines()]
    assert [(r["episode"], r["frame"], r["decision"]) for r in records] == [(0, 0, 0), (1, 0, 0)]
    assert all(r["task"] == TASK and "<answer>" in r["text"] and len(r["command"]) == 4 for r in records)
    assert 0 <= records[1]["time"] - records[0]["time"] < 600  # when each was decided (Unix s)
    lines = [m for m in caplog.messages if m.startswith("mobilevla_r1 decision:")]
    assert len(lines) == 2 and lines[1].startswith("mobilevla_r1 decision: episode 1 frame 0 -> ")
    texts = []
    for chunk in load_recording(str(rrd)).chunks():
        if str(chunk.entity_path) == f"/{REASONING_ENTITY}":
            texts += [row[0] for row in chunk.to_record_batch().to_pydict()["TextLog:text"]]
    assert len(texts) == 2 and texts[1].startswith("[ep 1 frame 0] ") and records[1]["text"] in texts[1]


def write_dataset(root: Path, names) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {"action": {"dtype": "float32", "shape": (4,), "names": list(names)},
                "observation.state": {"dtype": "float32", "shape": (2,), "names": ["a", "b"]}}
    ds = LeRobotDataset.create("local/t", fps=10, root=root, features=features, use_videos=False)
    for i in range(2):
        ds.add_frame({"action": np.array([0.1 * i, 0, 0, 1], np.float32), "observation.state": np.zeros(2, np.float32),
                      "task": TASK})
    ds.save_episode()
    ds.finalize()


def test_old_action_names_migrate_with_the_documented_command_and_merge_says_so(tmp_path, capsys):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_mobilevla.data import merge, migrate_action_names

    old, new = tmp_path / "old", tmp_path / "new"
    write_dataset(old, LEGACY_ACTION_NAMES)
    write_dataset(new, ACTION_NAMES)
    with pytest.raises(SystemExit, match=rf"{old}: its action is named .*'action_id'\].*"
                                         rf"python -m lerobot_mobilevla.data.migrate_action_names --root {old}"):
        merge.merge([old, new], tmp_path / "merged", "local/merged")
    migrate_action_names.main(["--root", str(old), "--root", str(new)])
    out = capsys.readouterr().out
    assert f"{old}: action names renamed to" in out and f"{new}: action names already" in out
    ds = LeRobotDataset("local/t", root=old)
    assert ds.meta.features["action"]["names"] == list(ACTION_NAMES) and float(ds[1]["action"][0]) == pytest.approx(0.1)
    assert merge.merge([old, new], tmp_path / "merged", "local/merged")["episodes"] == 2
    (tmp_path / "other" / "meta").mkdir(parents=True)
    (tmp_path / "other" / "meta" / "info.json").write_text(json.dumps({"features": {"action": {"names": ["j1.pos"]}}}))
    with pytest.raises(SystemExit, match=r"other/meta/info.json: features.action.names is \['j1.pos'\]"):
        migrate_action_names.main(["--root", str(tmp_path / "other")])
