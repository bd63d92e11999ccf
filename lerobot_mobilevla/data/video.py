"""How the expert datasets this project writes lay out their videos (one home for it).

One video file per episode and camera. LeRobot 0.6.1 decodes depth videos with PyAV only (torchcodec is
used for RGB), and PyAV seeks to the keyframe before the queried time: when that keyframe is the last
frame of the previous episode inside a concatenated HEVC file, the decoder can drop the next episode's
first frames ("Duplicate POC in a sequence") and `lerobot-train` stops with `FrameTimestampError` (seen at
1297.1 s of a 17,900-frame depth file of our expert data, the first frame of episode 126). With one file
per episode no seek crosses an episode boundary.
"""

from __future__ import annotations

#: `LeRobotDataset.create(video_files_size_in_mb=...)`: any positive size below one episode's video starts a
#: new file at every episode
ONE_FILE_PER_EPISODE_MB = 1e-6
