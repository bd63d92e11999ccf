"""`--policy.model` given as JSON on the command line: draccus (LeRobot's CLI parser) reads it as YAML 1.1,
where `1e-06` (no dot) is a string; the config turns such strings back into numbers, so the network builds."""

import json

import draccus
from test_policy_inputs import make_config

from lerobot_mobilevla.model.config import tiny
from lerobot_mobilevla.policy import MobileVLAR1Config
from lerobot_mobilevla.policy.modeling_mobilevla_r1 import MobileVLAR1Policy
from lerobot_mobilevla.policy.configuration_mobilevla_r1 import exponent_strings_to_floats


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
