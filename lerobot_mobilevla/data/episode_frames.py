"""Past RGB frames of training samples spread over their episode (the navila prompt recipe), read from the
LeRobotDataset itself: LeRobot's delta timestamps are fixed offsets, NaVILA's history depends on how far
into its episode a frame is (`prompt_recipes.navila_frame_indices`)."""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor


class EpisodeFrames:
    """Reads frames of the training dataset by global index (LeRobotDataset opened lazily, no delta timestamps).

    meta: LeRobot's `LeRobotDatasetMetadata` (repo_id, root); rgb_key: the camera whose frames are read.
    """

    def __init__(self, meta: Any, rgb_key: str) -> None:
        import numpy as np

        from .frame_column import FrameColumn

        self.meta, self.rgb_key = meta, rgb_key
        self._dataset = None
        episodes = getattr(meta, "episodes", None)
        if episodes is None or len(episodes) == 0:
            raise ValueError(f"{getattr(meta, 'root', 'the dataset')}: no episode metadata (meta/episodes) to find episode starts in")
        spans = list(zip(episodes["dataset_from_index"], episodes["dataset_to_index"], strict=True))
        index = np.concatenate([np.arange(start, end) for start, end in spans])
        position = np.concatenate([np.arange(end - start) for start, end in spans])
        self.position = FrameColumn.from_values("frames since episode start", index, position)

    def _frame(self, index: int) -> Tensor:
        if self._dataset is None:
            from lerobot.datasets.lerobot_dataset import LeRobotDataset

            self._dataset = LeRobotDataset(self.meta.repo_id, root=self.meta.root)
        return self._dataset[index][self.rgb_key]

    def history(self, index: Tensor, current: Tensor, num_frames: int) -> Tensor:
        """`(B, T, 3, H, W)` frames, oldest first, the batch's `current (B, 3, H, W)` last: NaVILA's picks over
        each sample's episode so far (by global `index`), black (0) before the episode's start."""
        from lerobot_mobilevla.policy.prompt_recipes import navila_frame_indices

        rows = []
        positions = self.position.lookup(index.cpu()).reshape(-1).tolist()
        for i, (global_index, position) in enumerate(zip(index.reshape(-1).tolist(), positions, strict=True)):
            start = int(global_index) - int(position)
            picks = navila_frame_indices(int(position) + 1, num_frames)[:-1]
            frames = [self._frame(start + p).to(current) if p >= 0 else torch.zeros_like(current[i]) for p in picks]
            rows.append(torch.stack([*frames, current[i]]))
        return torch.stack(rows)
