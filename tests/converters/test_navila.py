"""NaVILA-format video data: annotations.json + frame folders, answers parsed into the action vector."""

from __future__ import annotations

import json
import math

import numpy as np
import PIL.Image
from converter_helpers import convert
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_mobilevla import cot


def test_navila_folder_converts_with_parsed_answers_and_skip_bad(tmp_path):
    src = tmp_path / "navila"
    for i in range(4):
        p = src / "R2R" / "train" / "12" / f"frame_{i}.jpg"
        p.parent.mkdir(parents=True, exist_ok=True)
        PIL.Image.new("RGB", (40, 30), (i * 50, 20, 90)).save(p)
    q = '<image>\n<image>\nImagine you are a robot. Your instruction is: "Walk to the kitchen and stop." What next?'
    records = [
        {"video_id": "R2R_12", "q": q, "a": "The next action is turn left 30 degree.",
         "frames": ["R2R/train/12/frame_0.jpg", "R2R/train/12/frame_2.jpg"]},
        {"video_id": "R2R_12", "q": q, "a": "The next action is move forward 50 cm.", "frames": ["R2R/train/12/frame_0.jpg"]},
        {"video_id": "R2R_12", "q": q, "a": "I think I should stop because I have finished the instruction.",
         "frames": ["R2R/train/12/frame_3.jpg"]},
        {"video_id": "R2R_13", "q": q, "a": "The next action is move forward 25 cm.", "frames": ["R2R/train/13/frame_0.jpg"]},
        {"video_id": "R2R_14", "q": q, "frames": ["R2R/train/12/frame_1.jpg"]},
    ]
    (src / "annotations.json").write_text(json.dumps(records))
    proc = convert("navila", "--src", str(src), "--root", str(tmp_path / "ds"), "--repo-id", "t/navila", "--skip-bad")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "skipped items: 2" in proc.stdout
    assert "annotations.json (record 4): missing field 'a'" in proc.stdout
    assert "R2R/train/13/frame_0.jpg' not found" in proc.stdout  # missing frame names the file

    ds = LeRobotDataset("t/navila", root=tmp_path / "ds")
    assert ds.num_episodes == 1 and ds.num_frames == 3
    assert ds[0]["task"] == "Walk to the kitchen and stop."
    actions = np.stack([ds[i]["action"].numpy() for i in range(3)])  # ordered by frame number: 0, 2, 3
    move, stop = cot.action_id("move"), cot.action_id("stop")
    assert np.allclose(actions, [[0.5, 0, 0, move], [0, 0, math.pi / 6, move], [0, 0, 0, stop]], atol=1e-6)
    source = json.loads((tmp_path / "ds" / "meta" / "source_episodes.jsonl").read_text().splitlines()[0])
    assert source["source_answers"][0] == "The next action is move forward 50 cm."
