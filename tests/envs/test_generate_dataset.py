"""The expert dataset generator: real LeRobotDataset files, depth info and intrinsics, CoT rows, resume."""

import json

import numpy as np
import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.datasets.video_utils import get_safe_default_video_backend

from lerobot_mobilevla.cot import verify_completion
from lerobot_mobilevla.envs.generate_dataset import generate, jobs, parse_tasks


def test_jobs_only_append_when_episodes_grow():
    small, big = jobs(["go_to", "crawl"], 2, 5), jobs(["go_to", "crawl"], 3, 5)
    assert big[: len(small)] == small
    assert small == [("go_to", 5), ("crawl", 5), ("go_to", 6), ("crawl", 6)]
    with pytest.raises(SystemExit, match="valid: all, distinguish"):
        parse_tasks("go_to,teleport")


def test_generate_then_resume_without_duplicates(tmp_path):
    root = tmp_path / "sim"
    out = generate(["go_to"], 1, root, "local/sim_test", seed=3, image_size=32, num_points=32, progress=False)
    assert out["episodes"] == 1 and out["success"] == [("go_to", True)]
    again = generate(["go_to"], 1, root, "local/sim_test", seed=3, image_size=32, num_points=32, progress=False)
    assert again["frames"] == 0 and again["episodes"] == 1
    more = generate(["go_to"], 2, root, "local/sim_test", seed=3, image_size=32, num_points=32, progress=False)
    assert more["episodes"] == 2 and more["frames"] > 0

    ds = LeRobotDataset("local/sim_test", root=root)
    assert ds.num_episodes == 2
    depth_info = ds.meta.features["observation.images.depth"]["info"]
    assert depth_info["is_depth_map"] is True
    assert depth_info["camera.fx"] == pytest.approx(16.0) and depth_info["camera.cx"] == pytest.approx(15.5)
    assert ds.meta.features["action"]["names"] == ["x.vel", "y.vel", "theta.vel", "action_id.pos"]
    item = ds[0]
    assert item["observation.images.depth"].shape == (1, 32, 32)
    assert 0.0 < float(item["observation.images.depth"].min()) <= 10000.0  # decoded in mm
    assert item["observation.points"].shape == (32, 3) and item["task"].startswith("go to the")
    first_episode = [ds[i] for i in range(ds.meta.episodes[0]["length"])]
    step_rows = [r for it in first_episode for r in it["language_events"] if r["style"] == "cot_step"]
    assert len(step_rows) == len(first_episode)
    for it in first_episode[:5]:
        (row,) = [r for r in it["language_events"] if r["style"] == "cot_step"]
        ok, reason = verify_completion(row["content"], gt_velocity=it["action"][:3].numpy(), gt_action=int(it["action"][3]))
        assert ok, reason
    persistent = {r["style"] for r in first_episode[-1]["language_persistent"]}
    assert {"cot_episode", "cot_nav"} <= persistent

    # a different setting refuses to mix into the same dataset
    with pytest.raises(SystemExit, match="use another --root"):
        generate(["go_to"], 1, root, "local/sim_test", seed=4, image_size=32, num_points=32, progress=False)
    assert json.loads((root / "meta" / "mobilevla_generator.json").read_text())["episodes"] == 2


def test_one_video_file_per_episode_and_every_depth_frame_decodes(tmp_path):
    """LeRobot decodes RGB with torchcodec (FFmpeg's libraries from scripts/install_system_deps.sh) and depth
    with PyAV, whose keyframe seek must never cross an episode boundary: one video file per episode."""
    root = tmp_path / "sim"
    generate(["go_to", "crawl"], 1, root, "local/sim_files", seed=0, image_size=32, num_points=16, progress=False)
    ds = LeRobotDataset("local/sim_files", root=root)
    assert get_safe_default_video_backend() == "torchcodec", "FFmpeg shared libraries missing: run scripts/install_system_deps.sh"
    for key in ("observation.images.rgb", "observation.images.depth"):
        files = list(zip(ds.meta.episodes[f"videos/{key}/chunk_index"], ds.meta.episodes[f"videos/{key}/file_index"], strict=True))
        assert len(set(files)) == ds.num_episodes == 2, key
        assert all(t == 0.0 for t in ds.meta.episodes[f"videos/{key}/from_timestamp"]), key
    assert all(ds[i]["observation.images.depth"].shape == (1, 32, 32) for i in range(ds.num_frames))


def test_cli_reproducible_by_seed(tmp_path):
    from cli_env import run_main

    from lerobot_mobilevla.envs.generate_dataset import main

    args = ["--task", "crawl", "--episodes", "1", "--repo-id", "local/cli", "--seed", "2", "--image-size", "32", "--no-depth",
            "--no-points", "--root", str(tmp_path / "cli")]  # the RGB-only form LeRobot's image policies (ACT) take
    run = run_main(main, args, "lerobot_mobilevla.envs.generate_dataset")  # train.py's data stage runs it as -m
    assert run.returncode == 0, run.stderr[-2000:]
    assert "expert success 1/1" in run.stdout
    generate(["crawl"], 1, tmp_path / "api", "local/cli", seed=2, image_size=32, num_points=16, progress=False,
             use_depth=False, use_points=False)
    a, b = LeRobotDataset("local/cli", root=tmp_path / "cli"), LeRobotDataset("local/cli", root=tmp_path / "api")
    assert {k for k in a.meta.features if k.startswith("observation.")} == {"observation.images.rgb", "observation.state"}
    np.testing.assert_array_equal(np.stack([a[i]["action"] for i in range(a.num_frames)]),
                                  np.stack([b[i]["action"] for i in range(b.num_frames)]))


def test_a_perturbed_dataset_holds_the_experts_commands_and_resumes_only_as_made(tmp_path, capsys):
    from cli_env import refusal

    from lerobot_mobilevla.envs import MobileVLAEnv, TurnPerturbation, expert_rollout
    from lerobot_mobilevla.envs.generate_dataset import main

    root = tmp_path / "dart"
    out = generate(["go_to"], 1, root, "local/dart", seed=3, image_size=32, num_points=16, progress=False,
                   perturb_rate=0.1)
    assert out["success"] == [("go_to", True)]
    records = list(expert_rollout(MobileVLAEnv(task="go_to", image_size=32, num_points=16), 3,
                                  perturbation=TurnPerturbation(0.1)))
    assert any(r.executed is not None for r in records)
    ds = LeRobotDataset("local/dart", root=root)
    np.testing.assert_array_equal(np.stack([ds[i]["action"].numpy() for i in range(ds.num_frames)]),
                                  np.stack([r.action for r in records]))  # the labels: the expert's, not what ran
    meta = json.loads((root / "meta" / "mobilevla_generator.json").read_text())
    assert meta["perturbation"] == {"rate": 0.1, "max_wz": 0.6, "min_steps": 5, "max_steps": 15}
    with pytest.raises(SystemExit, match="use another --root"):  # the plain expert does not mix into it
        generate(["go_to"], 2, root, "local/dart", seed=3, image_size=32, num_points=16, progress=False)
    error = refusal(main, ["--root", str(tmp_path / "x"), "--repo-id", "local/x", "--perturb-rate", "2"], capsys)
    assert "--perturb-rate 2.0: expected a probability in [0, 1]" in error
    error = refusal(main, ["--root", str(tmp_path / "x"), "--repo-id", "local/x", "--perturb-rate", "0.1",
                           "--perturb-max-wz", "0"], capsys)
    assert "--perturb-max-wz 0.0: expected an offset > 0 rad/s" in error
    strong = tmp_path / "strong"
    main(["--task", "go_to", "--episodes", "1", "--seed", "3", "--image-size", "32", "--num-points", "16", "--root", str(strong),
          "--repo-id", "local/strong", "--perturb-rate", "0.1", "--perturb-max-wz", "1.5"])
    strong_meta = json.loads((strong / "meta" / "mobilevla_generator.json").read_text())
    assert strong_meta["perturbation"] == {"rate": 0.1, "max_wz": 1.5, "min_steps": 5, "max_steps": 15}
