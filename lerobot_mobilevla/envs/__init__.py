"""MobileVLA's MuJoCo world: the body, the six QUARD tasks, VLN apartments, the scripted expert and the
LeRobot / gymnasium registration.

Importing this package registers the gymnasium ids `MobileVLA/Quard-v0` (kwarg `task`) and
`MobileVLA/VLN-v0`, and LeRobot's `--env.type=mobilevla_quard` / `--env.type=mobilevla_vln`.

Public API: `MobileVLAWorld`, `WorldConfig`, `CameraSpec`, `BodyConfig`, `Layout`, `Prop`, `Episode`,
`make_episode`, `MobileVLAEnv`, `ScriptedExpert`, `expert_rollout`, `TurnPerturbation`, `QUARD_TASKS`,
`STATE_NAMES`.
"""

from gymnasium.envs.registration import register, registry

from .body import BodyConfig
from .camera import CameraSpec
from .configs import QUARD_GYM_ID, VLN_GYM_ID, MobileVLAQuardEnvConfig, MobileVLAVLNEnvConfig
from .episode import Episode
from .expert import ScriptedExpert
from .gym_env import MobileVLAEnv, make_episode
from .quard import QUARD_TASKS
from .rollout import TurnPerturbation, expert_rollout
from .scene import Layout, Prop
from .world import STATE_NAMES, MobileVLAWorld, WorldConfig

for _gym_id, _suite in ((QUARD_GYM_ID, "quard"), (VLN_GYM_ID, "vln")):
    if _gym_id not in registry:
        register(id=_gym_id, entry_point="lerobot_mobilevla.envs.gym_env:MobileVLAEnv", kwargs={"suite": _suite})

__all__ = [
    "BodyConfig", "CameraSpec", "Episode", "Layout", "MobileVLAEnv", "MobileVLAQuardEnvConfig",
    "MobileVLAVLNEnvConfig", "MobileVLAWorld", "Prop", "QUARD_TASKS", "STATE_NAMES", "ScriptedExpert", "TurnPerturbation",
    "WorldConfig", "expert_rollout", "make_episode",
]
