"""Every shipped preset in policy_configs/ loads with train.py's loader and its policy section (with each
SFT phase's own overrides) builds a valid MobileVLAR1Config, so a typo fails here and not an hour into a run."""

from __future__ import annotations

from pathlib import Path

import pytest
from cli_env import load_script

ROOT = Path(__file__).resolve().parent.parent
PRESETS = sorted((ROOT / "policy_configs").glob("*.json"))


def _train_module():
    return load_script(ROOT / "train.py", "train_script")


def test_the_documented_presets_are_shipped():
    assert {p.name for p in PRESETS} >= {"tiny.json", "tiny_results.json", "tiny_goal.json", "paper.json"}


@pytest.mark.parametrize("path", PRESETS, ids=lambda p: p.name)
def test_preset_loads_and_its_policy_config_is_valid(path):
    from lerobot_mobilevla.cot import DEFAULT_ACTIONS
    from lerobot_mobilevla.data.cot_targets import recipe_path
    from lerobot_mobilevla.policy import MobileVLAR1Config

    preset = _train_module().load_preset(path)
    assert preset["sft"]["phases"], f"{path.name}: no SFT phase"
    for phase in preset["sft"]["phases"]:
        recipe_path(phase["recipe"])  # raises with the packaged recipes listed when unknown
        flags = {k: v for k, v in {**preset["policy"], **phase.get("policy", {})}.items() if k != "type"}
        flags["device"] = "cpu"  # the paper preset names cuda; the config itself is what is checked
        cfg = MobileVLAR1Config(**flags)
        assert cfg.model["tokens_per_image"] == flags.get("tokens_per_image", cfg.model["tokens_per_image"])
        assert list(cfg.actions) == list(DEFAULT_ACTIONS)


def test_seed_offset_moves_every_training_seed_and_leaves_the_data():
    train = _train_module()
    preset = train.load_preset(ROOT / "policy_configs" / "tiny_scenes_stop.json")
    second = train.offset_seeds(preset, 1)
    assert [p["seed"] for p in second["sft"]["phases"]] == [1001, 1001, 1001, 2001, 3001]  # defaults 1000 / named
    assert second["grpo"]["grpo"]["seed"] == 4001 and second["data"] == preset["data"]
    assert "seed" not in preset["sft"]["phases"][0]  # the loaded preset is left as it was
    assert train.offset_seeds(train.load_preset(ROOT / "policy_configs" / "tiny.json"), 2)["grpo"]["grpo"]["seed"] == 2
