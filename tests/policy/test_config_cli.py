"""`--policy.model` given as JSON on the command line: draccus (LeRobot's CLI parser) reads it as YAML 1.1,
where `1e-06` (no dot) is a string; the config turns such strings back into numbers, so the network builds.
`--policy.model_overrides`: a partial network dict merged onto the preset's, checked against a checkpoint's."""

import json
from pathlib import Path

import draccus
import pytest
from lerobot.configs import PreTrainedConfig
from peft import PeftModel
from test_policy_inputs import make_config

from lerobot_mobilevla.model.config import tiny
from lerobot_mobilevla.policy import MobileVLAR1Config
from lerobot_mobilevla.policy.configuration_mobilevla_r1 import exponent_strings_to_floats
from lerobot_mobilevla.policy.modeling_mobilevla_r1 import MobileVLAR1Policy


def test_a_network_dict_from_the_command_line_builds_with_its_numbers():
    network = tiny().to_dict()
    network["vision"].update(patch_size=8, hidden_size=32, intermediate_size=64)
    network["tokens_per_image"] = 16
    flag = json.dumps(network)
    assert '"rms_norm_eps": 1e-06' in flag  # the form YAML 1.1 reads as a string
    cfg = draccus.parse(config_class=MobileVLAR1Config, args=[f"--model={flag}", "--device=cpu"])
    assert cfg.model["llm"]["rms_norm_eps"] == 1e-06 and isinstance(cfg.model["llm"]["rms_norm_eps"], float)
    policy = MobileVLAR1Policy(make_config(model=cfg.model))  # the parsed network, with a dataset's features
    assert policy.model.config.vision["patch_size"] == 8 and policy.prompt_text("go").count("<image>") == 16 * cfg.num_frames


def test_only_exponent_strings_change():
    raw = {"a": "1e-06", "b": ["2.5E3", "x1e5", "text", ".5e1"], "c": {"d": "1e", "e": 3, "f": "-4e+2"}}
    assert exponent_strings_to_floats(raw) == {"a": 1e-06, "b": [2500.0, "x1e5", "text", 5.0], "c": {"d": "1e", "e": 3, "f": -400.0}}


def test_a_partial_network_override_from_the_command_line_changes_only_its_fields():
    flag = json.dumps({"vision": {"patch_size": 8, "hidden_size": 32, "intermediate_size": 64, "layer_norm_eps": 1e-06}})
    cfg = draccus.parse(config_class=MobileVLAR1Config, args=[f"--model_overrides={flag}", "--device=cpu"])
    expected = tiny().to_dict()
    expected["vision"].update(patch_size=8, hidden_size=32, intermediate_size=64)
    assert cfg.model == expected  # the rest of the preset kept, the exponent read back as a number
    policy = MobileVLAR1Policy(make_config(model_overrides={**cfg.model_overrides, "tokens_per_image": 16}))
    assert policy.model.vision_tower.hidden_size == 32 and policy.prompt_text("go").count("<image>") == 16
    # A checkpoint's network (model given) must already hold the overrides: the same ones pass, others are named.
    assert make_config(model=policy.config.model, model_overrides=policy.config.model_overrides).model == policy.config.model
    with pytest.raises(ValueError, match=r"model_overrides vision.hidden_size=48 differs from the network's vision.hidden_size=32"):
        make_config(model=policy.config.model, model_overrides={"vision": {"hidden_size": 48}})


def test_an_unknown_override_field_names_its_path_and_the_known_fields():
    with pytest.raises(ValueError, match=r"network override 'vision.hiden_size': vision has no field 'hiden_size'; expected one of \[.*'hidden_size'"):
        make_config(model_overrides={"vision": {"hiden_size": 128}})
    with pytest.raises(ValueError, match=r"network override 'visio.hidden_size': the network has no field 'visio'"):
        make_config(model_overrides={"visio": {"hidden_size": 128}})
    with pytest.raises(ValueError, match="tokens_per_image must be a positive perfect square"):
        make_config(model_overrides={"tokens_per_image": 5})  # the merged network is validated as a whole


CHECKPOINTS = Path(__file__).resolve().parents[2] / "checkpoints"


@pytest.mark.parametrize("name", ["tiny_scenes_memory_sft", "tiny_scenes_memory_grpo_keeplast_s2000"])
def test_a_shipped_checkpoint_saved_before_the_one_homes_loads_with_them(name):
    """Saved with `num_frames` in the policy (3) and in the network (4, never read), `tokens_per_image` as its own
    field and the network's `lora`: the config keeps the policy's 3 frames, drops the network's copies and folds
    `tokens_per_image` into `model_overrides`; the GRPO checkpoint's adapter comes from the policy's LoRA fields."""
    saved = json.loads((CHECKPOINTS / name / "config.json").read_text())
    assert (saved["num_frames"], saved["model"]["num_frames"], saved["tokens_per_image"]) == (3, 4, 16) and "lora" in saved["model"]
    cfg = PreTrainedConfig.from_pretrained(CHECKPOINTS / name)
    assert cfg.num_frames == 3 and not {"num_frames", "lora"} & set(cfg.model)
    assert cfg.tokens_per_image is None and cfg.model_overrides["tokens_per_image"] == 16 == cfg.model["tokens_per_image"]
    policy = MobileVLAR1Policy.from_pretrained(CHECKPOINTS / name, config=cfg)
    assert policy.prompt_text("go").count("<image>") == 3 * 16
    assert isinstance(policy.model.llm, PeftModel) == saved["use_lora"]


def test_lerobots_peft_flags_are_refused_naming_the_policys_lora_fields():
    """lerobot-train calls `policy.wrap_with_peft` when any --peft.* flag is given: LoRA has one home here."""
    policy = MobileVLAR1Policy(make_config())
    with pytest.raises(ValueError, match=r"--policy.use_lora=true .*not LeRobot's --peft\.\* \(given: \{'method_type': 'LORA', 'r': 8\}\)"):
        policy.wrap_with_peft(peft_cli_overrides={"method_type": "LORA", "r": 8, "target_modules": None})
