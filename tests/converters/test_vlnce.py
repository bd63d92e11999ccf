"""R2R-CE / RxR-CE: the real trimmed R2R-CE sample converts and replays to its ground truth."""

from __future__ import annotations

import gzip
import json
import math
import shutil
from pathlib import Path

import numpy as np
import PIL.Image
import pytest
from converter_helpers import R2R_FIXTURE, convert
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from dataset_converters import vlnce
from dataset_converters.errors import SourceError
from dataset_converters.writer import ConversionWriter


def _gt(split_dir: Path) -> tuple[list[dict], dict]:
    episodes = json.loads(gzip.decompress((split_dir / "val_unseen.json.gz").read_bytes()))["episodes"]
    return episodes, json.loads(gzip.decompress((split_dir / "val_unseen_gt.json.gz").read_bytes()))


def test_habitat_turns_and_forward_steps():
    """Six left turns of 15 deg face -x (habitat: forward -z, y up); a forward step then moves 0.25 m along -x."""
    pos, rot = vlnce.replay([0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0], [2] * 6 + [1] + [3] * 6 + [1, 0])
    assert np.allclose(pos[7], [-0.25, 0.0, 0.0], atol=1e-9)
    assert math.isclose(vlnce.heading_of(rot[6]), math.pi / 2, abs_tol=1e-9)
    assert np.allclose(pos[-1], [-0.25, 0.0, -0.25], atol=1e-9)  # turned back, stepped along -z
    assert math.isclose(vlnce.heading_of(rot[-1]), 0.0, abs_tol=1e-9)


def test_all_20_real_episodes_convert_and_replay(tmp_path):
    root = tmp_path / "r2r"
    proc = convert("r2r-ce", "--src", str(R2R_FIXTURE), "--root", str(root), "--repo-id", "test/r2r",
                   "--commit-every", "8")
    assert proc.returncode == 0, proc.stderr[-3000:]
    episodes, gt = _gt(R2R_FIXTURE / "val_unseen")
    assert "episodes: 20" in proc.stdout and "replay_max_deviation_m" in proc.stdout

    ds = LeRobotDataset("test/r2r", root=root)
    assert ds.num_episodes == 20
    assert ds.num_frames == sum(len(gt[str(e["episode_id"])]["actions"]) for e in episodes)
    source = [json.loads(line) for line in (root / "meta" / "source_episodes.jsonl").read_text().splitlines()]
    assert [s["episode_id"] for s in source] == [e["episode_id"] for e in episodes]
    # Habitat slides along walls: measured here, the horizontal replay error stays under 0.1 m.
    assert max(s["replay_max_deviation_m"] for s in source) < 0.1
    info = json.loads((root / "meta" / "mobilevla_source.json").read_text())
    assert info["images"] is False and "trajectories" in info["note"]

    table = ds.hf_dataset.with_format("numpy")[:]
    from lerobot_mobilevla import cot

    for ep_index, episode in enumerate(episodes):
        g = gt[str(episode["episode_id"])]
        rows = np.flatnonzero(table["episode_index"] == ep_index)
        actions = table["action"][rows]
        discrete = table["vln.discrete_action"][rows].reshape(-1)
        assert discrete.tolist() == g["actions"]
        # NaVILA's mapping: 0.25 m = 0.5 m/s for 0.5 s, 15 deg = pi/6 rad/s for 0.5 s, stop = zeros.
        fwd, left, right, stop = (discrete == 1), (discrete == 2), (discrete == 3), (discrete == 0)
        assert np.allclose(actions[fwd], [0.5, 0, 0, cot.action_id("move")])
        assert np.allclose(actions[left], [0, 0, math.pi / 6, cot.action_id("move")], atol=1e-6)
        assert np.allclose(actions[right], [0, 0, -math.pi / 6, cot.action_id("move")], atol=1e-6)
        assert np.allclose(actions[stop], [0, 0, 0, cot.action_id("stop")]) and stop[-1]
        # Stored positions are the simulator's: the first is the start, the distinct ones are the GT locations.
        positions = table["vln.position"][rows]
        assert np.allclose(positions[0], episode["start_position"], atol=1e-5)
        distinct = positions[np.r_[True, np.any(np.diff(positions, axis=0) != 0, axis=1)]]
        assert np.allclose(distinct, np.asarray(g["locations"])[: len(distinct)], atol=1e-5)
        assert ds[int(rows[0])]["task"] == episode["instruction"]["instruction_text"].strip()


def test_frames_folder_gives_rgb_video_and_missing_frame_names_the_file(tmp_path):
    episodes, gt = _gt(R2R_FIXTURE / "val_unseen")
    frames = tmp_path / "frames"
    for episode in episodes[:2]:
        n = len(gt[str(episode["episode_id"])]["actions"])
        (frames / str(episode["episode_id"])).mkdir(parents=True)
        for i in range(n):
            PIL.Image.new("RGB", (32, 24), (i * 7 % 255, 90, 30)).save(frames / str(episode["episode_id"]) / f"frame_{i}.png")
    conversion = vlnce.build(R2R_FIXTURE, frames=frames)
    writer = ConversionWriter(tmp_path / "ds", "test/r2r_frames", conversion.fps, conversion.features,
                              conversion.source_info)
    summary = writer.run(conversion.items, skip_bad=True, progress_bar=False)
    # The other 18 episodes have no frames: with --skip-bad each is reported, naming the missing file.
    assert summary.episodes_total == 2 and len(summary.skipped) == 18
    item_id, reason = summary.skipped[0]
    assert item_id == f"val_unseen/{episodes[2]['episode_id']}"
    assert reason == f"{frames / str(episodes[2]['episode_id']) / 'frame_0.jpg'}: missing frame (file not found)"
    ds = LeRobotDataset("test/r2r_frames", root=tmp_path / "ds")
    item = ds[5]
    assert item["observation.images.rgb"].shape == (3, 24, 32)
    assert json.loads((tmp_path / "ds" / "meta" / "mobilevla_source.json").read_text())["images"] is True


def test_truncated_gzip_names_the_file_and_skip_bad_converts_the_rest(tmp_path, r2r_copy):
    good = r2r_copy / "val_unseen"
    bad = r2r_copy / "val_seen"
    bad.mkdir()
    shutil.copy(good / "val_unseen.json.gz", bad / "val_seen.json.gz")
    data = (good / "val_unseen_gt.json.gz").read_bytes()
    (bad / "val_seen_gt.json.gz").write_bytes(data[: len(data) // 2])

    conversion = vlnce.build(r2r_copy)
    writer = ConversionWriter(tmp_path / "a", "t/a", conversion.fps, conversion.features, conversion.source_info)
    with pytest.raises(SourceError, match=r"val_seen_gt.json.gz: truncated or corrupt gzip"):
        writer.run(conversion.items, progress_bar=False)

    proc = convert("r2r-ce", "--src", str(r2r_copy), "--root", str(tmp_path / "b"), "--repo-id", "t/b", "--skip-bad")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "skipped items: 1" in proc.stdout and "val_seen_gt.json.gz" in proc.stdout
    assert LeRobotDataset("t/b", root=tmp_path / "b").num_episodes == 20


def test_inconsistent_ground_truth_is_a_bad_item(r2r_copy):
    gt_path = r2r_copy / "val_unseen" / "val_unseen_gt.json.gz"
    gt = json.loads(gzip.decompress(gt_path.read_bytes()))
    first = next(iter(gt))
    gt[first]["locations"][5][0] += 2.0  # a GT location the actions cannot reach
    with gzip.open(gt_path, "wt") as f:
        json.dump(gt, f)
    items = list(vlnce.build(r2r_copy).items)
    with pytest.raises(SourceError, match=r"val_unseen_gt.json.gz: episode .* ends 2.\d\d m from the GT"):
        items[0].load()


def test_rxr_layout_languages_and_roles(tmp_path, r2r_copy):
    """RxR-CE files ({split}_{role}[_gt].json.gz, instructions with language) are found and filtered."""
    src = tmp_path / "rxr" / "val_unseen"
    src.mkdir(parents=True)
    data = json.loads(gzip.decompress((r2r_copy / "val_unseen" / "val_unseen.json.gz").read_bytes()))
    for i, ep in enumerate(data["episodes"]):
        ep["instruction"] = {"instruction_text": ep["instruction"]["instruction_text"], "instruction_id": i,
                             "language": "en-US" if i % 2 == 0 else "hi-IN", "annotator_id": 1}
    del data["instruction_vocab"]
    with gzip.open(src / "val_unseen_guide.json.gz", "wt") as f:
        json.dump(data, f)
    shutil.copy(r2r_copy / "val_unseen" / "val_unseen_gt.json.gz", src / "val_unseen_guide_gt.json.gz")
    conversion = vlnce.build(tmp_path / "rxr", variant="rxr", languages=["hi-IN"], roles=["guide"])
    items = list(conversion.items)
    assert len(items) == 10 and conversion.source_info["format"] == "rxr_ce"
    assert items[0].load().metadata["language"] == "hi-IN"


def test_wrong_fps_is_refused():
    with pytest.raises(ValueError, match="needs fps 2"):
        vlnce.build(R2R_FIXTURE, fps=10)
