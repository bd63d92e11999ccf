"""MobileVLA-CoT Nav / Step / Episode JSONL: canonical CoT in the language columns, source form kept."""

from __future__ import annotations

import json
import math

import numpy as np
import PIL.Image
import pyarrow.parquet as pq
import pytest
from converter_helpers import convert
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from dataset_converters import mobilevla_cot
from dataset_converters.decisions import normalise_path
from dataset_converters.errors import SourceError
from lerobot_mobilevla import cot


def _frames(root, names, size=(32, 24)):
    for name in names:
        p = root / name
        p.parent.mkdir(parents=True, exist_ok=True)
        PIL.Image.new("RGB", size, (len(name) * 9 % 255, 40, 200)).save(p)


def _language(root):
    tables = [pq.read_table(p) for p in sorted((root / "data").rglob("*.parquet"))]
    return [row for t in tables for row in t.select(["episode_index", "language_persistent", "language_events"]).to_pylist()]


def test_nav_jsonl_windows_paths_navila_answers_and_a_malformed_line(tmp_path):
    src = tmp_path / "cot"
    _frames(src, ["R2R/train/7/frame_0.jpg", "R2R/train/7/frame_1.jpg", "R2R/train/7/frame_2.jpg",
                  "R2R/train/9/frame_0.jpg"])
    base = {"scene_id": "mp3d/abc/abc.glb", "instruction": "Walk past the sofa and stop at the door.",
            "geodesic_distance": 4.2}
    lines = [
        {**base, "images": ["C:\\data\\R2R\\train\\7\\frame_0.jpg"], "timestep": 0, "current_heading_rad": 0.1,
         "think": "The sofa is ahead; I go forward.", "action": "The next action is move forward 75 cm."},
        {**base, "images": ["R2R\\train\\7\\frame_0.jpg", "R2R\\train\\7\\frame_2.jpg"], "timestep": 2,
         "response_raw": "<think>The door is reached.</think><answer>stop</answer>"},
        {**base, "images": ["R2R/train/7/frame_1.jpg"], "timestep": 1, "current_heading_rad": 0.1,
         "think": "The door is to the left.", "action_label": "turn left 30 degree"},
        {"scene_id": "mp3d/xyz/xyz.glb", "instruction": "Go up the stairs.", "images": ["R2R/train/9/frame_0.jpg"],
         "timestep": 0, "response_raw": "<think>Stairs ahead.</think><answer>[0.5, 0.0, 0.0, \"move\"]</answer>"},
    ]
    text = "\n".join(json.dumps(x) for x in lines[:2]) + "\n{\"instruction\": \"broken\", \n" + \
        "\n".join(json.dumps(x) for x in lines[2:]) + "\n"
    (src / "MobileVLA-CoT-Nav.jsonl").write_text(text)

    proc = convert("mobilevla-cot", "--src", str(src / "MobileVLA-CoT-Nav.jsonl"), "--root", str(tmp_path / "ds"),
                   "--repo-id", "t/nav")
    assert proc.returncode == 2 and "MobileVLA-CoT-Nav.jsonl:3: malformed JSON line" in proc.stderr

    conversion = mobilevla_cot.build(src / "MobileVLA-CoT-Nav.jsonl")
    from dataset_converters.writer import ConversionWriter

    writer = ConversionWriter(tmp_path / "ds2", "t/nav", conversion.fps, conversion.features, conversion.source_info)
    summary = writer.run(conversion.items, skip_bad=True, progress_bar=False)
    assert [s[0] for s in summary.skipped] == ["MobileVLA-CoT-Nav.jsonl:3"] and "malformed JSON line" in summary.skipped[0][1]
    assert summary.episodes_total == 2 and summary.frames_total == 4

    ds = LeRobotDataset("t/nav", root=tmp_path / "ds2")
    actions = np.stack([ds[i]["action"].numpy() for i in range(3)])  # trajectory 7, timesteps 0, 1, 2
    move, stop = cot.action_id("move"), cot.action_id("stop")
    assert np.allclose(actions, [[0.5, 0, 0, move], [0, 0, math.pi / 6, move], [0, 0, 0, stop]], atol=1e-6)
    rows = _language(tmp_path / "ds2")
    nav = [r["language_persistent"] for r in rows if r["episode_index"] == 0][0]
    assert [r["style"] for r in nav] == ["cot_nav"] * 3
    assert nav[0]["content"] == cot.format_completion("The sofa is ahead; I go forward.", 0.5, 0, 0, "move")
    assert nav[2]["content"] == cot.format_completion("The door is reached.", 0, 0, 0, "stop")
    for r in nav:
        assert cot.verify_completion(r["content"])[0]
    source = [json.loads(x) for x in (tmp_path / "ds2" / "meta" / "source_episodes.jsonl").read_text().splitlines()]
    assert source[0]["source_answers"] == ["The next action is move forward 75 cm.", "turn left 30 degree",
                                           "<think>The door is reached.</think><answer>stop</answer>"]
    assert source[0]["per_step"][0]["current_heading_rad"] == 0.1
    assert source[0]["images"][0].endswith("R2R/train/7/frame_0.jpg")


def test_step_and_episode_subsets(tmp_path):
    src = tmp_path / "cot"
    _frames(src, ["ep/a_0.png", "ep/a_1.png"])
    answer = cot.format_completion("Turn toward the box.", 0.0, 0.0, 0.5, "move")
    (src / "MobileVLA-CoT-Step.jsonl").write_text("\n".join(json.dumps(x) for x in [
        {"episode_id": "a", "instruction": "go to the box", "image": "ep/a_0.png", "step": 0, "response_raw": answer},
        {"episode_id": "a", "instruction": "go to the box", "image": "ep/a_1.png", "step": 1,
         "response_raw": "<think>At the box.</think><answer>{\"velocity\": [0, 0, 0], \"action\": \"unload\"}</answer>"},
    ]) + "\n")
    (src / "MobileVLA-CoT-Episode.jsonl").write_text(json.dumps(
        {"episode_id": "a", "instruction": "go to the box", "images": ["ep/a_0.png", "ep/a_1.png"],
         "think": "Plan: turn to the box, walk, unload. Outcome: success.", "answer": "[0.0, 0.0, 0.5, \"move\"]"}) + "\n")
    from dataset_converters.writer import ConversionWriter

    for subset, style, column in (("step", "cot_step", "language_events"), ("episode", "cot_episode", "language_persistent")):
        conversion = mobilevla_cot.build(src / f"MobileVLA-CoT-{subset.title()}.jsonl")
        root = tmp_path / subset
        ConversionWriter(root, f"t/{subset}", conversion.fps, conversion.features, conversion.source_info).run(
            conversion.items, progress_bar=False)
        rows = _language(root)
        assert len(rows) == 2
        texts = [r["content"] for row in rows for r in (row[column] or []) if r["style"] == style]
        if subset == "step":
            assert texts == [answer, cot.format_completion("At the box.", 0, 0, 0, "unload")]
        else:  # one persistent row, seen from every frame
            assert set(texts) == {cot.format_completion("Plan: turn to the box, walk, unload. Outcome: success.",
                                                        0, 0, 0.5, "move")}
        assert LeRobotDataset(f"t/{subset}", root=root).meta.has_language_columns


def test_paths_and_unparsable_answer():
    assert str(normalise_path("C:\\data\\R2R\\train\\7\\frame_0.jpg")) == "data/R2R/train/7/frame_0.jpg"
    assert str(normalise_path("R2R\\train\\7\\frame_0.jpg")) == "R2R/train/7/frame_0.jpg"
    assert str(normalise_path("/abs/x.jpg")) == "/abs/x.jpg"
    from dataset_converters.decisions import parse_decision

    with pytest.raises(SourceError, match="f.jsonl:4: answer does not parse as a command"):
        parse_decision("", "I would rather sing.", "f.jsonl:4")
