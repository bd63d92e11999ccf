"""The sport call `UnitreeGo2.send_action` makes for one policy command, for the DDS tests to expect: the api ids
of `Move`, `StopMove` and the gestures, and `sport_call`."""

from __future__ import annotations

from lerobot_mobilevla.cot import DEFAULT_ACTIONS, VelocityLimits, action_label, safe_command
from lerobot_mobilevla.robots import UnitreeGo2Config

MOVE, STOP = 1008, 1003
GESTURE_API_IDS = {"hello": 1016, "stretch": 1017, "jump": 1031, "dance": 1022}  # configs.GO2_GESTURE_APIS' methods


def sport_call(vector, cfg: UnitreeGo2Config) -> tuple[int, dict]:
    """[vx, vy, wz, action id] -> (api id, its JSON parameter) after `cfg`'s limits: a move `Move` {x, y, z} (m/s,
    rad/s), an allowed gesture its api {}, anything else (refused, non-finite, stop) `StopMove` {}."""
    command = safe_command(vector, DEFAULT_ACTIONS, VelocityLimits(cfg.max_vx, cfg.max_vy, cfg.max_wz))
    label = action_label(command[3], DEFAULT_ACTIONS)
    if label == "move" or (label == "crawl" and cfg.crawl == "walk"):
        return MOVE, {"x": float(command[0]), "y": float(command[1]), "z": float(command[2])}
    if label in GESTURE_API_IDS and label in cfg.allowed_gestures:
        return GESTURE_API_IDS[label], {}
    return STOP, {}
