"""Video encoder settings of the datasets this project writes (one home for them).

Depth: LeRobot's default depth encoder (HEVC Main 12, gray12le, lossless) with B-frames off. Where
torchcodec cannot load FFmpeg (this project's CPU machines), LeRobot decodes with PyAV, which seeks to the
previous keyframe and decodes forward until it passes the queried time. With B-frames, the decoder can
emit a frame out of presentation order right after an episode boundary of the concatenated file, and the
query then fails with `FrameTimestampError` (seen at 1297.1 s of a 17,900-frame depth file during
lerobot-train). Without B-frames, decode order is presentation order and every timestamp decodes.
"""

from __future__ import annotations

from lerobot.configs import DepthEncoderConfig

DEPTH_X265_PARAMS = "lossless=1:bframes=0"


def depth_encoder() -> DepthEncoderConfig:
    """LeRobot's depth encoder defaults (depth range, log quantiser, HEVC lossless) with B-frames off."""
    return DepthEncoderConfig(extra_options={"x265-params": DEPTH_X265_PARAMS})
