"""Import shim that LeRobot's plugin discovery imports (`register_third_party_plugins`).

Importing it registers the `mobilevla_r1` policy, its processor steps, the MuJoCo envs,
the sim robot and the teleoperators, all by importing :mod:`lerobot_mobilevla`.
"""

import lerobot_mobilevla  # noqa: F401  (registration happens on import)
