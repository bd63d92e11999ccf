"""`FrameHistory`: the past RGB frames a policy with `num_frames > 1` reads in closed loop.

Training reads frames t-(T-1)s ... t-s, t from the dataset (LeRobot's delta timestamps, clamped to the
episode, so an episode's first frame stands in for the frames before it). In closed loop the env hands
one frame per control step; this keeps the last (T-1)s + 1 of them and picks the same offsets, with the
same stand-in at the episode's start. With `sampling="episode"` (the navila prompt recipe) it keeps the
whole episode and picks NaVILA's frames (`prompt_recipes.navila_frame_indices`: spread evenly over the
episode so far, the current one last, black frames in front of a short episode), as training does.
"""

from __future__ import annotations

from collections import deque

import torch
from torch import Tensor


class FrameHistory:
    """The last `(num_frames - 1) * stride + 1` frames (`sampling="stride"`) or every frame of the episode
    (`sampling="episode"`) of a batch of episodes run in lockstep."""

    def __init__(self, num_frames: int, stride: int, sampling: str = "stride") -> None:
        if num_frames < 1 or stride < 1:
            raise ValueError(f"FrameHistory: expected num_frames >= 1 and stride >= 1, got {num_frames}, {stride}")
        if sampling not in ("stride", "episode"):
            raise ValueError(f"FrameHistory: sampling={sampling!r}, expected 'stride' or 'episode'")
        self.num_frames, self.stride, self.sampling = num_frames, stride, sampling
        self.frames: deque[Tensor] = deque(maxlen=None if sampling == "episode" else (num_frames - 1) * stride + 1)

    def clear(self) -> None:
        """Forget every frame (an episode starts)."""
        self.frames.clear()

    def push(self, frame: Tensor) -> None:
        """Add this control step's frames (B, C, H, W). A batch of another size or image shape starts a new
        history (new episodes)."""
        if frame.dim() != 4:
            raise ValueError(f"FrameHistory.push: expected one frame per episode (B, C, H, W), got {tuple(frame.shape)}")
        if self.frames and self.frames[-1].shape != frame.shape:
            self.clear()
        self.frames.append(frame)

    def stacked(self) -> Tensor:
        """The model's frames now -> (B, T, C, H, W), oldest first: t-(T-1)s ... t, clamped to the first frame."""
        if not self.frames:
            raise ValueError("FrameHistory.stacked: no frame pushed since the episode started")
        if self.sampling == "episode":
            from .prompt_recipes import navila_frame_indices

            black = torch.zeros_like(self.frames[-1])
            picks = navila_frame_indices(len(self.frames), self.num_frames)
            return torch.stack([self.frames[i] if i >= 0 else black for i in picks], dim=1)
        newest = len(self.frames) - 1
        picks = [max(0, newest - k * self.stride) for k in reversed(range(self.num_frames))]
        return torch.stack([self.frames[i] for i in picks], dim=1)
