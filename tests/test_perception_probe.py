"""scripts/perception_probe.py end to end on a tiny sample of real expert frames (MuJoCo), and its scoring."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
from cli_env import load_script, refusal, run_main

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "perception_probe.py"
CHECKPOINT = ROOT / "checkpoints" / "tiny_scenes_stop_sft"


def frames_of(probe, **columns):
    """A `Frames` of the given columns, every frame rendered and probed, each its own episode."""
    n = len(columns["distance"])
    return probe.Frames(rgb=np.zeros((n, 3, 8, 8), np.uint8), index=np.arange(n), first=np.arange(n),
                        rgb_in_view=columns["in_view"], **columns)


@pytest.fixture(scope="module")
def probe():
    return load_script(SCRIPT, "perception_probe")


def test_probe_runs_end_to_end_on_expert_frames(probe, tmp_path):
    out = tmp_path / "probe.json"
    done = run_main(probe.main, ["--tasks=go_to", "--episodes=3", "--frame-stride=8", "--sizes", "64", "--towers",
                                 "siglip-random", "effnet-imagenet", f"--policy-path={CHECKPOINT}", "--mlp-epochs=2",
                                 "--condition-on-target", "--history-frames", "1", "3", "--history-strides", "5", "10",
                                 "--perturb-rate=0.05",
                                 f"--json={out}"],
                    "scripts/perception_probe.py")
    assert done.returncode == 0, done.stderr[-3000:]
    result = json.loads(out.read_text())
    fit, tune, test = result["settings"]["frames"]
    assert re.search(r"target in view, per task: go_to (0|1)\.\d\d", done.stdout)
    assert fit > tune > 0 and test > 0  # episode 0 fits, 1 tunes, 2 tests, for each task
    rows = {(r["tower"], r["history"], r["stride"], r["probe"]): r for r in result["rows"]}
    assert set(rows) == {("constant", 0, 0, "-"), *((t, h, s, p) for t in ("siglip-random", "effnet-imagenet", "policy")
                                                    for h, s in ((1, 0), (3, 5), (3, 10)) for p in ("ridge", "mlp"))}
    words = int(done.stdout.split(" words, ")[0].rsplit(" ", 1)[-1])  # go_to's colours and shapes, a column each
    assert words >= 2
    assert rows[("effnet-imagenet", 1, 0, "ridge")]["features"] == 4 * 1280 + words
    assert rows[("siglip-random", 1, 0, "mlp")]["features"] == 4 * 64 + words
    assert rows[("siglip-random", 3, 5, "mlp")]["features"] == 3 * 4 * 64 + words  # three memory frames side by side
    assert rows[("policy", 1, 0, "ridge")]["features"] == 16 * 128 + words  # the checkpoint's own 16 tokens of width 128
    assert re.search(r"out of view with a side 0\.\d\d .*older memory frame for \S+ \(3 x 5\), \S+ \(3 x 10\)", done.stdout)
    assert "| siglip-random | 64 | 3 x 10 | mlp |" in done.stdout
    for row in rows.values():
        assert row["distance_mae_m"] >= 0 and 0 <= row["bearing_mae_deg"] <= 180 and 0 <= row["in_view_balanced_acc"] <= 1
        assert math.isnan(row["side_in_view_acc"]) or 0 <= row["side_in_view_acc"] <= 1
        assert math.isnan(row["side_out_of_view_acc"]) or 0 <= row["side_out_of_view_acc"] <= 1
        assert f"| {row['tower']} | " in done.stdout and f"{row['bearing_mae_deg']:.1f}" in done.stdout


def test_scores_wrap_the_bearing_and_balance_the_classes(probe):
    bearing = np.array([math.pi - 0.01, 0.0, 0.5, -0.5])
    frames = frames_of(probe, distance=np.array([1.0, 2.0, 3.0, 4.0]), bearing=bearing,
                       in_view=np.array([True, True, True, False]), split=np.full(4, 2), task=np.zeros(4, int),
                       target=np.array(["the red cube"] * 4))
    pred = probe.targets(frames)
    pred[0, 1:3] = [math.sin(-math.pi + 0.01), math.cos(-math.pi + 0.01)]  # 2 cm of arc across the +-180 deg seam
    pred[:, 3] = 1.0  # always "in view": right on the three seen frames, wrong on the one unseen
    scores = probe.scores(pred, frames, np.ones(4, bool))
    assert scores["distance_mae_m"] == pytest.approx(0.0, abs=1e-12)
    assert scores["bearing_mae_deg"] == pytest.approx(math.degrees(0.02) / 4)
    assert scores["bearing_in_view_mae_deg"] == pytest.approx(math.degrees(0.02) / 3)  # frame 3 is out of view
    assert scores["in_view_balanced_acc"] == pytest.approx(0.5)
    # frames 0 and 2 have a side (1 at 0 deg has none, 3 is out of view); frame 0's read, across the seam, is the other side
    assert scores["side_in_view_acc"] == pytest.approx(0.5)
    assert scores["side_out_of_view_acc"] == pytest.approx(1.0)  # frame 3 alone: out of view, 29 deg to the right
    pred[2, 1] = -pred[2, 1]  # frame 2 read on the wrong side too
    pred[3, 1] = -pred[3, 1]  # and frame 3
    scores = probe.scores(pred, frames, np.ones(4, bool))
    assert scores["side_in_view_acc"] == pytest.approx(0.0) and scores["side_out_of_view_acc"] == pytest.approx(0.0)


def test_target_words_has_a_column_per_word_of_the_instructed_phrases(probe):
    frames = frames_of(probe, distance=np.ones(3), bearing=np.zeros(3), in_view=np.ones(3, bool), split=np.zeros(3, int),
                       task=np.zeros(3, int), target=np.array(["the red cube", "", "the blue cube"]))
    assert probe.target_words(frames).tolist() == [[0, 1, 1], [0, 0, 0], [1, 1, 0]]  # blue, cube, red


def test_probe_refuses_too_few_episodes(probe, capsys):
    assert "needs at least 3 per task" in refusal(probe.main, ["--tasks=go_to", "--episodes=2"], capsys)


def test_memory_frames_are_a_stride_apart_and_clamped_to_the_episode_start(probe):
    frames = probe.expert_frames(["go_to"], 3, 8, 64)
    assert len(frames.rgb) == len(frames.rgb_in_view) > frames.index.max() and (frames.rgb_in_view[frames.index] == frames.in_view).all()
    assert len(set(frames.first.tolist())) == 3 and (frames.index[frames.index == frames.first] == np.unique(frames.first)).all()
    h = probe.memory_indices(frames, 3, 10)
    assert h.shape == (len(frames.index), 3) and (h[:, 0] == frames.index).all()  # the frame itself first
    assert (h == np.maximum(frames.first[:, None], frames.index[:, None] - [0, 10, 20])).all()
    assert (h[:, 2] == frames.first).any() and (h[:, 2] > frames.first).any()  # padded rows beside full ones
    assert (h[frames.index == frames.first] == frames.first[frames.index == frames.first, None]).all()
