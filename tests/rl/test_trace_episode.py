"""scripts/trace_episode.py follows a checkpoint through a real MuJoCo episode, printing its decisions and the
distance and bearing to the goal, sampled as eval.py's T 0.7 runs are."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from cli_env import load_script, run_main


def test_trace_episode_script_follows_a_checkpoint_through_an_episode(sft_checkpoint, tmp_path):
    trace = load_script(Path(__file__).resolve().parents[2] / "scripts" / "trace_episode.py", "trace_episode")
    done = run_main(trace.main, [f"--policy-path={sft_checkpoint}", "--task=go_to", "--seeds=10000", "--every=20",
                                 "--n-action-steps=10", "--temperature=0.7"], "scripts/trace_episode.py")
    assert done.returncode == 0, done.stderr[-3000:]
    assert "seed 10000: 'go to the" in done.stdout
    distances = [float(d) for d in re.findall(r"d=\s*([0-9.]+) m", done.stdout)]
    end = re.search(r"end after (\d+) steps: closest ([0-9.]+) m, final ([0-9.]+) m, called stop: (True|False)", done.stdout)
    assert end and distances, done.stdout[-2000:]
    steps, closest, final = int(end[1]), float(end[2]), float(end[3])
    assert 1 <= steps <= 200 and closest <= min(distances) + 1e-2 and final == pytest.approx(distances[-1], abs=1e-2)
    assert (end[4] == "True") == (steps < 200)  # only a stop ends go_to before its 20 s limit
    bearings = [float(b) for b in re.findall(r"bearing=\s*([-+0-9]+)[* ] deg", done.stdout)]
    assert len(bearings) == len(distances) and all(-180 <= b <= 180 for b in bearings), done.stdout[-2000:]
    ending = re.search(r"seed 10000: (success|failed stop|time-out), ([0-9.]+) m, bearing\s*([-+0-9]+)[* ] deg, (\d+) steps",
                       done.stdout)
    assert ending and float(ending[2]) == final and float(ending[3]) == bearings[-1] and int(ending[4]) == steps
    tally = re.search(r"target in view (\d+)/(\d+), out of view (\d+)/(\d+)", done.stdout)
    assert tally and int(tally[1]) <= int(tally[2]) and int(tally[3]) <= int(tally[4])
    assert int(tally[2]) + int(tally[4]) <= steps
    in_view = re.search(r"target in view in (\d+)/(\d+) control steps", done.stdout)
    assert in_view and int(in_view[2]) == steps and int(in_view[1]) <= steps
