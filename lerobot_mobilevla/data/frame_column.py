"""A numeric per-frame column of a LeRobotDataset, looked up by the frame's global `index`.

LeRobot's processor pipeline keeps only `observation.*`, `action` and a fixed set of metadata keys, so a
training-only column such as our generator's `expert.goal` never reaches `policy.forward`; the frame's
`index` does (as for the CoT targets, `cot_targets.py`), and the policy reads the column from the files.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import torch


class FrameColumn:
    """`values[index]` of one fixed-size float column (`key`) of the dataset at `root`.

    Raises ValueError naming the file when a parquet file lacks the column.
    """

    def __init__(self, root: str | Path, key: str):
        self.key = key
        indices, rows = [], []
        files = sorted((Path(root) / "data").rglob("*.parquet"))
        for path in files:
            if key not in pq.read_schema(path).names:
                raise ValueError(f"{path}: has no column '{key}' (expected in every data file of the dataset)")
            table = pq.read_table(path, columns=["index", key])
            indices.append(np.asarray(table.column("index").to_pylist(), dtype=np.int64))
            rows.append(np.asarray(table.column(key).to_pylist(), dtype=np.float32))
        if not files:
            raise ValueError(f"{root}: no data/*.parquet files to read '{key}' from")
        self._set_values(np.concatenate(indices), np.concatenate(rows))

    @classmethod
    def from_values(cls, key: str, index: np.ndarray, values: np.ndarray) -> FrameColumn:
        """A column computed elsewhere: `values (N, ...)` of the frames with global `index (N,)`."""
        column = cls.__new__(cls)
        column.key = key
        column._set_values(np.asarray(index, dtype=np.int64), np.asarray(values, dtype=np.float32))
        return column

    def _set_values(self, index: np.ndarray, values: np.ndarray) -> None:
        self._values = np.zeros((int(index.max()) + 1, *values.shape[1:]), dtype=np.float32)
        self._values[index] = values
        self._known = np.zeros(len(self._values), dtype=bool)
        self._known[index] = True

    @classmethod
    def from_dataset_meta(cls, meta: object, key: str) -> FrameColumn | None:
        """From LeRobot's `LeRobotDatasetMetadata`; `None` when the dataset has no feature `key`."""
        if meta is None or key not in getattr(meta, "features", {}):
            return None
        return cls(meta.root, key)

    def lookup(self, indices: torch.Tensor) -> torch.Tensor:
        """`(B,)` global frame indices -> `(B, *column shape)` float32; unknown indices raise KeyError."""
        idx = indices.detach().cpu().long().numpy().reshape(-1)
        unknown = idx[(idx < 0) | (idx >= len(self._values))]
        if unknown.size == 0:
            unknown = idx[~self._known[idx]]
        if unknown.size:
            raise KeyError(f"frame index {int(unknown[0])} has no '{self.key}' value in this dataset")
        return torch.from_numpy(self._values[idx])

