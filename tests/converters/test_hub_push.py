"""`python -m dataset_converters ... --push-to-hub` uploads the converted LeRobotDataset (not the resume
bookkeeping) with LeRobot's card and version tag, and a user elsewhere loads it back by repo id alone; through
`huggingface_hub`'s real client against a minimal Hub on 127.0.0.1 (`tests/hub_server.py`)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
import torch
from converter_helpers import make_quard_tree, run_cli
from lerobot.datasets.lerobot_dataset import LeRobotDataset

REPO_ID = "someone/quard_pushed"
LOAD_BACK = """
import json, sys, torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset
ds = LeRobotDataset(sys.argv[1], depth_output_unit="m")  # no root: downloaded from the Hub into the cache
frames = [ds[i] for i in range(ds.num_frames)]
print(json.dumps({"root": str(ds.root), "episodes": ds.num_episodes, "frames": ds.num_frames,
                  "actions": [f["action"].tolist() for f in frames], "tasks": [f["task"] for f in frames],
                  "depth_mean": [round(f["observation.images.depth"].mean().item(), 4) for f in frames]}))
"""


@pytest.mark.e2e
def test_converted_dataset_pushes_and_loads_back_by_repo_id(tmp_path, local_hub):
    src = make_quard_tree(tmp_path / "src", [("go_avoid_green_cube", "go to the green cube and avoid the obstacle", 6),
                                             ("crawl_bar", "crawl under the bar slowly", 6)])
    root = tmp_path / "ds"
    hub_env = local_hub.client_env(tmp_path / "hf_home")
    proc = run_cli("quard", "--src", str(src), "--root", str(root), "--repo-id", REPO_ID, "--fps", "25", "--push-to-hub",
                   env=hub_env)
    assert proc.returncode == 0, proc.stderr[-3000:]

    pushed = local_hub.files("dataset", REPO_ID)
    assert (root / "meta" / "conversion" / "progress.json").is_file()  # kept locally for a resume ...
    assert not any(path.startswith("meta/conversion/") for path in pushed)  # ... and not uploaded
    assert json.loads(pushed["meta/info.json"]) == json.loads((root / "meta" / "info.json").read_text())
    assert any(path.startswith("data/") and path.endswith(".parquet") for path in pushed)
    assert any(path.startswith("videos/observation.images.rgb/") for path in pushed)
    assert "meta/source_episodes.jsonl" in pushed and "lerobot" in pushed["README.md"].decode()
    info = json.loads(pushed["meta/info.json"])
    assert local_hub.repos[("dataset", REPO_ID)].tags[info["codebase_version"]]  # LeRobot reads by this tag

    env = {**os.environ, "OMP_NUM_THREADS": "1", **hub_env, "HF_LEROBOT_HOME": str(tmp_path / "elsewhere")}
    loaded = subprocess.run([sys.executable, "-c", LOAD_BACK, REPO_ID], capture_output=True, text=True, timeout=240, env=env)
    assert loaded.returncode == 0, loaded.stderr[-3000:]
    pulled = json.loads(loaded.stdout.strip().splitlines()[-1])
    assert str(tmp_path / "elsewhere") in pulled["root"]

    local = LeRobotDataset(REPO_ID, root=root, depth_output_unit="m")
    frames = [local[i] for i in range(local.num_frames)]
    assert (pulled["episodes"], pulled["frames"]) == (local.num_episodes, local.num_frames) == (2, 8)
    assert torch.tensor(pulled["actions"]).equal(torch.stack([f["action"] for f in frames]))
    assert pulled["tasks"] == [f["task"] for f in frames]
    assert pulled["depth_mean"] == [round(f["observation.images.depth"].mean().item(), 4) for f in frames]
