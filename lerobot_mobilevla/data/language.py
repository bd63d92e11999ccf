"""CoT text in LeRobot's language columns: the project's styles and the one writer everybody uses.

Styles (registered in :mod:`lerobot.datasets.language` on import, see ``docs/CONTRACTS.md`` section 4):

- ``cot_step`` (``language_events``): the full canonical completion for the command of that frame;
  its timestamp is the frame's exact timestamp.
- ``cot_episode`` (``language_persistent``): the episode-level plan / outcome summary (timestamp 0).
- ``cot_nav`` (``language_persistent``): how the instruction maps onto the path so far (active from its
  timestamp on).

Rows are written after the frames are saved, the way ``lerobot-annotate`` does it: staged per episode
(``EpisodeStaging``) and merged into the parquet shards by ``LanguageColumnsWriter``. Rows already in the
dataset are kept for every episode that is not given new rows (and, with ``append=True``, for those too).
"""

from __future__ import annotations

import tempfile
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq
from lerobot.datasets import language as lr_language

COT_STEP = "cot_step"
COT_EPISODE = "cot_episode"
COT_NAV = "cot_nav"
COT_STYLES = (COT_STEP, COT_EPISODE, COT_NAV)
_PERSISTENT_COT_STYLES = {COT_EPISODE, COT_NAV}
_EVENT_COT_STYLES = {COT_STEP}
_STAGING_MODULE = "plan"  # any of LeRobot's staging module names; the writer reads them all


def register_cot_styles() -> None:
    """Declare the project's styles and their columns to LeRobot (idempotent)."""
    lr_language.EXTENDED_STYLES.update(COT_STYLES)
    lr_language.STYLE_REGISTRY.update(COT_STYLES)
    lr_language.PERSISTENT_STYLES.update(_PERSISTENT_COT_STYLES)
    lr_language.EVENT_ONLY_STYLES.update(_EVENT_COT_STYLES)


register_cot_styles()


def _existing_rows(path: Path, row_offset: int, row_count: int, timestamps: tuple[float, ...]) -> list[dict[str, Any]]:
    """The language rows an episode already has, as staging rows (events get their frame's timestamp)."""
    table = pq.read_table(path, columns=None)
    if lr_language.LANGUAGE_PERSISTENT not in table.column_names:
        return []
    persistent = table.column(lr_language.LANGUAGE_PERSISTENT).to_pylist()[row_offset : row_offset + row_count]
    events = table.column(lr_language.LANGUAGE_EVENTS).to_pylist()[row_offset : row_offset + row_count]
    rows: list[dict[str, Any]] = [dict(row) for row in (persistent[0] if persistent else [])]
    for frame_events, ts in zip(events, timestamps, strict=True):
        rows.extend({**row, "timestamp": float(ts)} for row in frame_events or [])
    return rows


def _staging_row(row: Mapping[str, Any], frame_timestamps: tuple[float, ...], where: str) -> dict[str, Any]:
    """Validate one ``{"style", "timestamp", "content"}`` row and shape it for LeRobot's writer."""
    from lerobot.annotations.steerable_pipeline.reader import snap_to_frame

    style = row.get("style")
    if style not in COT_STYLES:
        raise ValueError(f"{where}: style {style!r} is not one of {COT_STYLES}")
    content = row.get("content")
    if not isinstance(content, str) or not content.strip():
        raise ValueError(f"{where}: 'content' must be a non-empty string, got {content!r}")
    try:
        timestamp = float(row.get("timestamp", 0.0))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{where}: 'timestamp' must be a number of seconds, got {row.get('timestamp')!r}") from exc
    if style in _EVENT_COT_STYLES:
        timestamp = snap_to_frame(timestamp, frame_timestamps)
    return {
        "role": row.get("role", "assistant"),
        "content": content,
        "style": style,
        "timestamp": timestamp,
        "camera": None,
        "tool_calls": None,
    }


def write_cot_rows(
    root: str | Path,
    rows_by_episode: Mapping[int, Iterable[Mapping[str, Any]]],
    append: bool = False,
) -> int:
    """Write CoT rows into the language columns of the LeRobotDataset at ``root``.

    Args:
        root: dataset root (the folder holding ``meta/`` and ``data/``), frames already saved.
        rows_by_episode: episode index -> rows ``{"style": one of COT_STYLES, "timestamp": s,
            "content": str}``; ``cot_step`` timestamps are snapped to the nearest frame.
        append: keep the rows an episode already has and add these (default: replace them).

    Returns the number of rows written. Raises ``ValueError`` naming the episode and field on bad rows;
    nothing is written then.
    """
    from lerobot.annotations.steerable_pipeline.executor import Executor
    from lerobot.annotations.steerable_pipeline.reader import iter_episodes
    from lerobot.annotations.steerable_pipeline.staging import EpisodeStaging
    from lerobot.annotations.steerable_pipeline.writer import LanguageColumnsWriter

    root = Path(root)
    records = list(iter_episodes(root))
    known = {record.episode_index for record in records}
    unknown = sorted(set(rows_by_episode) - known)
    if unknown:
        raise ValueError(f"{root}: episodes {unknown} are not in the dataset (it has {sorted(known)})")

    written = 0
    with tempfile.TemporaryDirectory(prefix="cot_staging_") as staging_dir:
        for record in records:
            ts = tuple(float(t) for t in record.frame_timestamps)
            new_rows = [
                _staging_row(row, ts, f"{root} episode {record.episode_index} row {i}")
                for i, row in enumerate(rows_by_episode.get(record.episode_index, ()))
            ]
            keep_old = append or record.episode_index not in rows_by_episode
            old_rows = _existing_rows(record.data_path, record.row_offset, record.row_count, ts) if keep_old else []
            EpisodeStaging(Path(staging_dir), record.episode_index).write(_STAGING_MODULE, old_rows + new_rows)
            written += len(new_rows)
        LanguageColumnsWriter().write_all(records, Path(staging_dir), root)
    Executor._ensure_annotation_metadata_in_info(root)  # language features + tools in meta/info.json
    return written
