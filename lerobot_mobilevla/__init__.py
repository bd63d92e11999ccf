"""MobileVLA-R1 for LeRobot: importing this package registers everything with LeRobot.

Registered on import (each guarded so that one missing optional piece never hides the others):
- the `mobilevla_r1` policy config (`--policy.type=mobilevla_r1`) and its processor steps,
- the MuJoCo envs (`--env.type=mobilevla_quard`, `--env.type=mobilevla_vln`),
- the sim robot and the keyboard / scripted teleoperators for `lerobot-record`.
"""

import importlib
import logging

__version__ = "0.1.0"

_REGISTERING_MODULES = (
    "lerobot_mobilevla.data.language",  # project language styles (cot_step, cot_episode, cot_nav)
    "lerobot_mobilevla.policy",
    "lerobot_mobilevla.envs",
    "lerobot_mobilevla.robots",
)

for _name in _REGISTERING_MODULES:
    try:
        importlib.import_module(_name)
    except ModuleNotFoundError as exc:  # a sub-package not written yet, or an optional dependency
        if exc.name is not None and exc.name.startswith("lerobot_mobilevla"):
            logging.getLogger(__name__).debug("skipping %s: %s", _name, exc)
        else:
            raise
