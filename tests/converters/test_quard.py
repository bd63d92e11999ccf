"""QUARD (QUART-Online raw layout): fixtures built in the real layout, plus one real 640x480 frame."""

from __future__ import annotations

import json

import numpy as np
import PIL.Image
import pytest
from converter_helpers import QUARD_REAL_FRAME, convert, make_quard_episode, make_quard_tree
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from dataset_converters import quard
from dataset_converters.errors import SourceError
from dataset_converters.writer import ConversionWriter
from lerobot_mobilevla import cot


def test_two_episodes_downsampled_with_depth_labels_and_full_command(tmp_path):
    src = make_quard_tree(tmp_path / "src", [("go_avoid_green_cube", "go to the green cube and avoid the obstacle", 10),
                                             ("crawl_bar", "crawl under the bar slowly", 10)])
    root = tmp_path / "ds"
    proc = convert("quard", "--src", str(src), "--root", str(root), "--repo-id", "t/quard", "--fps", "25")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "episodes: 2" in proc.stdout and "50 Hz -> 25 Hz" in proc.stdout

    ds = LeRobotDataset("t/quard", root=root, depth_output_unit="m")
    # Steps 0, 2, 4, 6, 8 and the terminate step 9 of each episode.
    assert ds.num_episodes == 2 and ds.num_frames == 12
    depth_info = ds.meta.features["observation.images.depth"]["info"]
    assert depth_info["is_depth_map"] and depth_info["camera.fx"] == pytest.approx(32.0)  # 64 px, 90 deg hfov

    by_episode = {}
    for i in range(ds.num_frames):
        item = ds[i]
        by_episode.setdefault(int(item["episode_index"]), []).append(item)
    for frames in by_episode.values():
        task = frames[0]["task"]
        steps = [0, 2, 4, 6, 8, 9]
        labels = [cot.action_label(int(f["action"][3])) for f in frames]
        expected = "crawl" if task.startswith("crawl") else "move"
        assert labels == [expected] * 5 + ["stop"]
        for f, step in zip(frames, steps, strict=False):
            assert f["observation.images.depth"].mean().item() == pytest.approx(1.0 + 0.1 * step, abs=0.01)
            command = f["quard.command"].numpy()
            assert command[0] == (1.0 if step == 9 else 0.0)  # terminate flag
            assert command[1] == pytest.approx(0.4) and command[3] == pytest.approx(0.01 * step)
            assert command[6:9].tolist() == pytest.approx([0.5, 0.0, 0.0])  # 'gait ' (trailing space in QUARD)
        assert frames[0]["action"].tolist() == pytest.approx([0.4, 0.0, 0.0, cot.action_id(expected)])
        assert frames[-1]["action"][:3].tolist() == [0.0, 0.0, 0.0]
        assert frames[0]["observation.state"].tolist() == pytest.approx([0.36, 0.01, 0.02, 0.3, 0.0])
    source = [json.loads(x) for x in (root / "meta" / "source_episodes.jsonl").read_text().splitlines()]
    assert {s["task_type"] for s in source} == {"crawl", "go_avoid"}
    assert source[0]["info"]["tar_obj"] == "green cube"


def test_real_640x480_frame_converts(tmp_path):
    src = tmp_path / "src" / "sim_quadruped_data_v1"
    make_quard_episode(src / "go_avoid_green_cube" / "000000", "go to the green cube and avoid the obstacle", 2,
                       size=(640, 480), rgb_frame=QUARD_REAL_FRAME)
    conversion = quard.build(tmp_path / "src", fps=50, use_depth=False)
    writer = ConversionWriter(tmp_path / "ds", "t/q640", conversion.fps, conversion.features, conversion.source_info)
    writer.run(conversion.items, progress_bar=False)
    ds = LeRobotDataset("t/q640", root=tmp_path / "ds")
    decoded = (ds[0]["observation.images.rgb"].permute(1, 2, 0).numpy() * 255).astype(np.float32)
    original = np.asarray(PIL.Image.open(QUARD_REAL_FRAME).convert("RGB"), dtype=np.float32)
    assert decoded.shape == (480, 640, 3)
    assert np.abs(decoded - original).mean() < 8.0  # lossy AV1, same picture


DAMAGES = {
    "evil_pickle": "command/003.npy: unsafe or invalid pickle: refused global 'posix.system'",
    "object_pickle": "action/002.npy: unsafe or invalid pickle: refused global 'fractions.Fraction'",
    "missing_column": "info.csv: missing column(s) ['traj_len']",
    "wrong_size": "image/004.png: image is 32x24, expected 64x48",
    "missing_frame": "image/005.png: missing frame (file not found)",
}


def _damage(episode_dir, damage: str) -> None:
    if damage == "evil_pickle":
        import os

        class Evil:
            def __reduce__(self):
                return (os.system, ("echo pwned",))

        np.save(episode_dir / "command" / "003.npy", {"x_vel_cmd": Evil()}, allow_pickle=True)
    elif damage == "object_pickle":
        from fractions import Fraction

        np.save(episode_dir / "action" / "002.npy", {"joint_pos": Fraction(1, 3)}, allow_pickle=True)
    elif damage == "missing_column":
        header, row = ([x.split(",") for x in (episode_dir / "info.csv").read_text().splitlines()])
        k = header.index("traj_len")
        (episode_dir / "info.csv").write_text(",".join(header[:k] + header[k + 1:]) + "\n"
                                              + ",".join(row[:k] + row[k + 1:]) + "\n")
    elif damage == "wrong_size":
        PIL.Image.new("RGB", (32, 24)).save(episode_dir / "image" / "004.png")
    elif damage == "missing_frame":
        (episode_dir / "image" / "005.png").unlink()


def test_bad_items_name_the_file_and_skip_bad_converts_the_rest(tmp_path):
    names = list(DAMAGES)
    src = make_quard_tree(tmp_path / "src", [("go_to_red_cube", f"go to the red cube {n}", 6) for n in names]
                          + [("go_to_red_cube", "go to the red cube", 6)])
    episode_dirs = sorted((src / "sim_quadruped_data_v1" / "go_to_red_cube").iterdir())
    for episode_dir, name in zip(episode_dirs, names, strict=False):
        _damage(episode_dir, name)

    # Without --skip-bad: each bad item raises an error naming its file and what was wrong.
    items = list(quard.build(src, fps=50).items)
    for item, name in zip(items, names, strict=False):
        with pytest.raises(SourceError) as err:
            list(item.load().frames)
        assert f"{item.path}/{DAMAGES[name]}" in str(err.value)
    proc = convert("quard", "--src", str(src), "--root", str(tmp_path / "a"), "--repo-id", "t/a", "--fps", "50",
                   "--skip-bad")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert f"skipped items: {len(names)}" in proc.stdout
    for name in names:
        assert DAMAGES[name] in proc.stdout
    ds = LeRobotDataset("t/a", root=tmp_path / "a")
    assert ds.num_episodes == 1 and ds.num_frames == 6 and ds[0]["task"] == "go to the red cube"


def test_bad_item_stops_the_run_without_skip_bad(tmp_path):
    src = make_quard_tree(tmp_path / "src", [("go_to_red_cube", "go to the red cube", 4)] * 2)
    bad = src / "sim_quadruped_data_v1" / "go_to_red_cube" / "000001"
    _damage(bad, "evil_pickle")
    np.save(bad / "command" / "003.npy", np.load(bad / "command" / "000.npy", allow_pickle=True).item())
    (bad / "image" / "002.png").unlink()
    proc = convert("quard", "--src", str(src), "--root", str(tmp_path / "a"), "--repo-id", "t/a", "--fps", "50")
    assert proc.returncode == 2
    assert f"error: {bad / 'image' / '002.png'}: missing frame (file not found)" in proc.stderr


def test_label_rule():
    assert quard.action_label("unload", terminal=True) == "unload"
    assert quard.action_label("unload", terminal=False) == "move"
    assert quard.action_label("crawl", terminal=False) == "crawl"
    assert quard.action_label("go_through", terminal=True) == "stop"
    with pytest.raises(SourceError, match="does not start with one of"):
        quard.task_type("swim_lake")
    with pytest.raises(ValueError, match="must divide QUARD's 50 Hz"):
        quard.build(QUARD_REAL_FRAME.parent, fps=15)
