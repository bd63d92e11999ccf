"""Merging generator datasets (DAgger's aggregation) through LeRobot's merge: every frame of each source comes
back in the merged dataset, its point cloud, action, task, CoT rows and camera frames included."""

import hashlib
import json

import pytest
import torch
from cli_env import refusal, run_main
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_mobilevla.data.cot_targets import CoTTargets
from lerobot_mobilevla.data.merge import main as merge_main
from lerobot_mobilevla.envs.generate_dataset import generate


@pytest.fixture(scope="module")
def sources(tmp_path_factory):
    root = tmp_path_factory.mktemp("sources")
    generate(["go_to"], 1, root / "a", "local/a", seed=3, image_size=32, num_points=32, progress=False)
    generate(["go_through"], 2, root / "b", "local/b", seed=5, image_size=32, num_points=32, progress=False)
    return root / "a", root / "b"


def test_the_merged_dataset_holds_every_source_frame_in_order(sources, tmp_path):
    a_root, b_root = sources
    out_root = tmp_path / "merged"
    run = run_main(merge_main, ["--root", str(a_root), "--root", str(b_root), "--out-root", str(out_root), "--repo-id",
                                "local/merged"], "lerobot_mobilevla.data.merge")
    assert run.returncode == 0, run.stderr[-3000:]
    a, b = LeRobotDataset("local/a", root=a_root), LeRobotDataset("local/b", root=b_root)
    merged = LeRobotDataset("local/merged", root=out_root)
    assert merged.num_episodes == 3 and merged.num_frames == a.num_frames + b.num_frames
    record = json.loads((out_root / "meta" / "mobilevla_merge.json").read_text())
    assert [s["first_episode"] for s in record["sources"]] == [0, 1]

    a_targets = CoTTargets.from_dataset_meta(a.meta, "mobilevla_cot_step")
    b_targets = CoTTargets.from_dataset_meta(b.meta, "mobilevla_cot_step")
    merged_targets = CoTTargets.from_dataset_meta(merged.meta, "mobilevla_cot_step")
    assert len(merged_targets) == merged.num_frames
    # the first frame of each source, the last of the first, and one inside the second source's second episode
    pairs = [(a, a_targets, 0, 0), (a, a_targets, a.num_frames - 1, a.num_frames - 1),
             (b, b_targets, 0, a.num_frames), (b, b_targets, b.num_frames - 3, a.num_frames + b.num_frames - 3)]
    for source, targets, i, j in pairs:
        want, got = source[i], merged[j]
        assert int(got["index"]) == j
        assert int(got["episode_index"]) == int(want["episode_index"]) + (0 if source is a else a.num_episodes)
        assert got["task"] == want["task"]
        for key in ("observation.points", "observation.state", "action", "expert.goal"):
            assert torch.equal(got[key], want[key]), key
        for key in ("observation.images.rgb", "observation.images.depth"):
            assert got[key].shape == want[key].shape
            assert torch.allclose(got[key].float(), want[key].float(), atol=0.02 * float(want[key].float().abs().max()) + 1e-6), key
        assert merged_targets.target_for(j, got["task"]) == targets.target_for(i, want["task"])
    # the video files are the sources' own, copied (LeRobot's concatenated files of an 818-episode merge failed its
    # frame-timestamp check at training)
    assert video_digests(out_root) == sorted(video_digests(a_root) + video_digests(b_root))


def video_digests(root) -> list[str]:
    """The sha256 of every mp4 under `root`/videos, sorted."""
    return sorted(hashlib.sha256(path.read_bytes()).hexdigest() for path in (root / "videos").rglob("*.mp4"))


def test_bad_sources_are_refused_and_nothing_is_overwritten(sources, tmp_path, capsys):
    a_root, b_root = sources
    taken = tmp_path / "taken"
    taken.mkdir()
    (taken / "keep.txt").write_text("mine")
    args = ["--repo-id", "local/m", "--root", str(a_root)]
    assert "exists and is not empty" in refusal(merge_main, [*args, "--root", str(b_root), "--out-root", str(taken)], capsys)
    assert (taken / "keep.txt").read_text() == "mine"
    error = refusal(merge_main, [*args, "--root", str(tmp_path / "nowhere"), "--out-root", str(tmp_path / "m")], capsys)
    assert "nowhere: no meta/info.json there" in error


def test_help_explains_the_merge(capsys):
    with pytest.raises(SystemExit) as stopped:
        merge_main(["--help"])
    assert stopped.value.code == 0
    out = capsys.readouterr().out
    assert "policy-visited ones in one training set" in out  # the whole summary, not its first line
    assert "--out-root" in out and "huggingface/lerobot#2445" in out
