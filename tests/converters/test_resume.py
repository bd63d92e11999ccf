"""An interrupted conversion resumes: finished episodes are never rewritten, none lost or duplicated."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from converter_helpers import make_quard_tree
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from dataset_converters import quard
from dataset_converters.errors import SourceError
from dataset_converters.writer import ConversionWriter

N_EPISODES, N_STEPS = 6, 5
# Rewritten on every save by LeRobot itself (counters, running stats, task table): restored, not kept.
_META_REWRITTEN = {"meta/info.json", "meta/stats.json", "meta/tasks.parquet"}


def _hashes(root: Path, rel_paths) -> dict[str, str]:
    return {p: hashlib.sha256((root / p).read_bytes()).hexdigest() for p in rel_paths}


def _committed(root: Path) -> dict:
    return json.loads((root / "meta" / "conversion" / "progress.json").read_text())


def _check_complete(root: Path, repo_id: str) -> None:
    ds = LeRobotDataset(repo_id, root=root)
    assert ds.num_episodes == N_EPISODES and ds.num_frames == N_EPISODES * N_STEPS  # fps 50: one frame per step
    tasks = [ds[i * N_STEPS]["task"] for i in range(N_EPISODES)]
    assert sorted(tasks) == sorted(f"go to the red cube {k}" for k in range(N_EPISODES))  # none lost, none twice
    assert [int(ds[i]["frame_index"]) for i in range(N_STEPS)] == list(range(N_STEPS))
    ids = [json.loads(x)["item_id"] for x in (root / "meta" / "source_episodes.jsonl").read_text().splitlines()]
    assert len(ids) == len(set(ids)) == N_EPISODES


@pytest.fixture
def quard_src(tmp_path) -> Path:
    return make_quard_tree(tmp_path / "src", [("go_to_red_cube", f"go to the red cube {k}", N_STEPS)
                                              for k in range(N_EPISODES)], size=(32, 24))


def test_killed_subprocess_resumes_without_rewriting_or_duplicating(tmp_path, quard_src):
    root = tmp_path / "ds"
    args = [sys.executable, "-m", "dataset_converters", "quard", "--src", str(quard_src), "--root", str(root),
            "--repo-id", "t/kill", "--fps", "50", "--commit-every", "1", "--no-progress", "--no-depth"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    progress = root / "meta" / "conversion" / "progress.json"
    deadline = time.monotonic() + 120
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            if progress.is_file() and _committed(root)["episodes"] >= 2:
                break
            time.sleep(0.01)
        proc.send_signal(signal.SIGKILL)  # no clean-up of any kind
    finally:
        proc.wait(timeout=30)
    state = _committed(root)
    assert 2 <= state["episodes"] < N_EPISODES, "the run finished before it could be killed"
    kept = [p for p in state["files"] if p not in _META_REWRITTEN]
    before = _hashes(root, kept)

    conversion = quard.build(quard_src, fps=50, use_depth=False)  # the same settings as the killed CLI run
    summary = ConversionWriter(root, "t/kill", conversion.fps, conversion.features, conversion.source_info,
                               commit_every=1).run(conversion.items, progress_bar=False)
    assert summary.already_done == state["episodes"] and summary.episodes_total == N_EPISODES
    assert _hashes(root, kept) == before  # committed episodes' files untouched
    _check_complete(root, "t/kill")


def test_error_mid_way_then_rerun_resumes(tmp_path, quard_src):
    """A run stopped by a bad item (no --skip-bad) keeps what it finished; fixing the source and rerunning completes it."""
    bad = quard_src / "sim_quadruped_data_v1" / "go_to_red_cube" / "000003" / "image" / "002.png"
    bad.rename(bad.with_suffix(".bak"))
    conversion = quard.build(quard_src, fps=50, use_depth=False)
    writer = ConversionWriter(tmp_path / "ds", "t/err", conversion.fps, conversion.features, conversion.source_info,
                              commit_every=2)
    with pytest.raises(SourceError, match="002.png: missing frame"):
        writer.run(conversion.items, progress_bar=False)
    assert _committed(tmp_path / "ds")["episodes"] == 3  # the three before the bad one, committed on the way out
    assert not list((tmp_path / "ds").glob("images/**/*.png"))  # the bad episode's staged frames were dropped

    bad.with_suffix(".bak").rename(bad)
    conversion = quard.build(quard_src, fps=50, use_depth=False)
    writer = ConversionWriter(tmp_path / "ds", "t/err", conversion.fps, conversion.features, conversion.source_info,
                              commit_every=2)
    summary = writer.run(conversion.items, progress_bar=False)
    assert summary.already_done == 3 and summary.episodes_written == 3
    _check_complete(tmp_path / "ds", "t/err")


def test_other_settings_or_foreign_folder_are_refused(tmp_path, quard_src):
    conversion = quard.build(quard_src, fps=50, use_depth=False)
    ConversionWriter(tmp_path / "ds", "t/x", 50, conversion.features, conversion.source_info).run(
        conversion.items, max_episodes=1, progress_bar=False)
    other = quard.build(quard_src, fps=25, use_depth=False)
    with pytest.raises(ValueError, match="holds a conversion with other settings"):
        ConversionWriter(tmp_path / "ds", "t/x", 25, other.features, other.source_info).open()
    (tmp_path / "foreign").mkdir()
    (tmp_path / "foreign" / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="holds no conversion in progress"):
        ConversionWriter(tmp_path / "foreign", "t/y", 50, conversion.features, conversion.source_info).open()
