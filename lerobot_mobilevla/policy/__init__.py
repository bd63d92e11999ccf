"""The `mobilevla_r1` LeRobot policy (configuration / modeling / processor, LeRobot's layout).

Importing this package registers the config (`--policy.type=mobilevla_r1`) and the processor step;
LeRobot's factory finds `modeling_mobilevla_r1.MobileVLAR1Policy` and
`processor_mobilevla_r1.make_mobilevla_r1_pre_post_processors` from the config's module name.
"""

from .configuration_mobilevla_r1 import MobileVLAR1Config
from .processor_mobilevla_r1 import MobileVLADepthToPointsStep, make_mobilevla_r1_pre_post_processors

__all__ = ["MobileVLAR1Config", "MobileVLADepthToPointsStep", "make_mobilevla_r1_pre_post_processors"]
