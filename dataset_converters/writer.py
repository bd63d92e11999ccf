"""The one place that writes converted episodes into a LeRobotDataset v3.

Every converter hands :class:`ConversionWriter` a stream of :class:`SourceItem` (one per source
episode). The writer

- creates the dataset with ``LeRobotDataset.create`` (features per docs/CONTRACTS.md section 3),
- adds each episode's frames and saves it; a bad item (:class:`SourceError`) either stops the run
  or, with ``skip_bad``, is dropped (its half-written buffer cleared) and reported,
- commits every ``commit_every`` episodes: ``finalize()`` closes every parquet/video file, then a
  snapshot of ``meta/info.json``, ``stats.json``, ``tasks.parquet`` and the list of files on disk is
  recorded in ``meta/conversion/progress.json`` (atomic rename) with the source item ids done,
- resumes an interrupted run: files written after the last commit are removed, the committed
  metadata restored, and the dataset reopened with ``LeRobotDataset.resume`` (which appends into
  new files, so committed episodes are never rewritten); items already done are not converted again,
- writes the CoT text through ``lerobot_mobilevla.data.language.write_cot_rows`` once all frames are
  in, keeps per-episode source metadata in ``meta/source_episodes.jsonl`` and dataset-level source
  facts in ``meta/mobilevla_source.json``, prints a summary and optionally pushes to the Hub.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lerobot.datasets.lerobot_dataset import LeRobotDataset

from .errors import SourceError

logger = logging.getLogger(__name__)

CONVERSION_DIR = Path("meta") / "conversion"
PROGRESS_FILE = CONVERSION_DIR / "progress.json"
SOURCE_INFO_FILE = Path("meta") / "mobilevla_source.json"
SOURCE_EPISODES_FILE = Path("meta") / "source_episodes.jsonl"
_SNAPSHOT_FILES = (Path("meta") / "info.json", Path("meta") / "stats.json", Path("meta") / "tasks.parquet")
# What --push-to-hub leaves out: the resume bookkeeping (the dataset proper and our source records go up).
HUB_IGNORE_PATTERNS = ["images/**", f"{CONVERSION_DIR.as_posix()}/**"]


@dataclass
class EpisodeData:
    """One converted episode, ready to write.

    ``frames`` yields feature dicts (numpy values, no ``task``); it may be lazy and raise
    :class:`SourceError` part-way. ``cot_rows`` are rows for ``write_cot_rows`` with either a
    ``timestamp`` (s) or a ``frame_index`` (converted here to the frame's exact timestamp).
    ``metadata`` is the source's per-episode record (JSON-serialisable).
    """

    task: str
    frames: Iterable[dict]
    cot_rows: list[dict] = field(default_factory=list)
    metadata: dict = field(default_factory=dict)


@dataclass
class SourceItem:
    """A source episode: a stable id (for resume and reports), the file it comes from, a loader."""

    item_id: str
    path: str
    load: Callable[[], EpisodeData]


def failed_item(item_id: str, error: SourceError) -> SourceItem:
    """An item standing for a whole source file that could not be read (reported like any bad item)."""

    def _raise() -> EpisodeData:
        raise error

    return SourceItem(item_id=item_id, path=error.path, load=_raise)


@dataclass
class Summary:
    """What a run did. ``skipped`` holds ``(item_id, reason)``; ``notes`` are converter figures."""

    root: str
    episodes_total: int = 0
    frames_total: int = 0
    episodes_written: int = 0
    frames_written: int = 0
    already_done: int = 0
    skipped: list[tuple[str, str]] = field(default_factory=list)
    notes: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict:
        return {**self.__dict__, "skipped": [list(s) for s in self.skipped]}

    def render(self) -> str:
        lines = [
            f"dataset: {self.root}",
            f"episodes: {self.episodes_total} ({self.episodes_written} written now, {self.already_done} already done)",
            f"frames: {self.frames_total} ({self.frames_written} written now)",
            f"skipped items: {len(self.skipped)}",
        ]
        lines += [f"  - {item}: {reason}" for item, reason in self.skipped]
        lines += [f"{key}: {value}" for key, value in self.notes.items()]
        return "\n".join(lines)


def prefetch(frames: Iterable[dict], depth: int = 16) -> Iterator[dict]:
    """Iterate ``frames`` in a background thread, ``depth`` ahead, so that reading and decoding the
    source overlaps LeRobot's own image writing and video encoding. Exceptions are re-raised here."""
    import queue
    import threading

    q: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()
    done = object()

    def work() -> None:
        try:
            for frame in frames:
                while not stop.is_set():
                    try:
                        q.put(frame, timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if stop.is_set():
                    return
            q.put(done)
        except BaseException as exc:  # handed to the consumer
            q.put(exc)

    thread = threading.Thread(target=work, daemon=True, name="source-prefetch")
    thread.start()
    try:
        while True:
            item = q.get()
            if item is done:
                return
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()
        thread.join(timeout=5)


def _atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.parent.mkdir(parents=True, exist_ok=True)
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _json_default(value: Any) -> Any:
    if hasattr(value, "tolist"):
        return value.tolist()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


class ConversionWriter:
    """Writes :class:`SourceItem` streams into a LeRobotDataset at ``root``, resumably.

    Args:
        root: dataset directory (created; an unfinished conversion there is resumed).
        repo_id: the dataset's ``repo_id``.
        fps: frames per second of the written dataset.
        features: LeRobot feature specs (without the default index columns).
        source_info: dataset-level source facts for ``meta/mobilevla_source.json`` (format, splits,
            whether images are present, ...); its ``format`` and the features form the run's
            fingerprint, which a resumed run must match.
        commit_every: episodes between commits (the most work an interruption can lose).
        robot_type: stored in ``info.json``.
        dataset_kwargs: passed to ``LeRobotDataset.create`` / ``resume`` (encoders, threads).
    """

    def __init__(
        self,
        root: str | Path,
        repo_id: str,
        fps: int,
        features: dict[str, dict],
        source_info: dict[str, Any],
        commit_every: int = 50,
        robot_type: str | None = None,
        dataset_kwargs: dict[str, Any] | None = None,
    ):
        if commit_every < 1:
            raise ValueError(f"commit_every must be >= 1, got {commit_every}")
        self.root = Path(root)
        self.repo_id = repo_id
        self.fps = int(fps)
        self.features = features
        self.source_info = source_info
        self.commit_every = commit_every
        self.robot_type = robot_type
        self.dataset_kwargs = dict(dataset_kwargs or {})
        self.fingerprint = self._fingerprint()
        self._dataset: LeRobotDataset | None = None
        self._progress: dict[str, Any] = {}
        self._pending: list[dict] = []  # episodes saved since the last commit

    # ── opening, committing, rolling back ─────────────────────────────

    def _fingerprint(self) -> str:
        spec = {
            "format": self.source_info.get("format"),
            "fps": self.fps,
            "features": {k: [v["dtype"], list(v["shape"])] for k, v in sorted(self.features.items())},
        }
        return hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:16]

    def _empty_progress(self) -> dict[str, Any]:
        return {
            "fingerprint": self.fingerprint,
            "repo_id": self.repo_id,
            "commit": 0,
            "episodes": 0,
            "frames": 0,
            "items": {},  # item_id -> episode_index
            "files": [],
            "records": [],  # conversion/episodes-*.jsonl files, in order
            "language_written": False,
        }

    def open(self) -> None:
        """Create the dataset, or roll an interrupted conversion back to its last commit and reopen it."""
        progress_path = self.root / PROGRESS_FILE
        if self.root.exists() and any(self.root.iterdir()):
            if not progress_path.is_file():
                raise FileExistsError(
                    f"{self.root} exists and holds no conversion in progress ({PROGRESS_FILE} missing); "
                    "choose a new --root or remove it"
                )
            progress = json.loads(progress_path.read_text())
            if progress.get("fingerprint") != self.fingerprint:
                raise ValueError(
                    f"{self.root} holds a conversion with other settings (format/fps/features fingerprint "
                    f"{progress.get('fingerprint')} != {self.fingerprint}); use a new --root"
                )
            if progress["episodes"] == 0:
                shutil.rmtree(self.root)  # nothing was committed: start over
            else:
                self._progress = progress
                self._rollback()
                return
        elif self.root.exists():
            self.root.rmdir()
        self._progress = self._empty_progress()
        self._dataset = LeRobotDataset.create(
            repo_id=self.repo_id,
            fps=self.fps,
            features=self.features,
            root=self.root,
            robot_type=self.robot_type,
            use_videos=True,
            **self.dataset_kwargs,
        )
        _atomic_write_text(self.root / SOURCE_INFO_FILE, json.dumps(self.source_info, indent=2))
        _atomic_write_text(progress_path, json.dumps(self._progress))

    def _list_files(self) -> list[str]:
        skip = {PROGRESS_FILE.as_posix()}
        out = []
        for path in sorted(self.root.rglob("*")):
            rel = path.relative_to(self.root).as_posix()
            if path.is_file() and rel not in skip and not rel.startswith(f"{CONVERSION_DIR.as_posix()}/snapshot-"):
                out.append(rel)
        return out

    def _rollback(self) -> None:
        """Remove everything written after the last commit and restore its metadata."""
        keep = set(self._progress["files"])
        snapshot = self.root / CONVERSION_DIR / f"snapshot-{self._progress['commit']:06d}"
        removed = 0
        for path in sorted(self.root.rglob("*"), reverse=True):
            rel = path.relative_to(self.root).as_posix()
            if rel == PROGRESS_FILE.as_posix() or path == snapshot or snapshot in path.parents:
                continue
            if path.is_file() and rel not in keep:
                path.unlink()
                removed += 1
            elif path.is_dir() and not any(path.iterdir()):
                path.rmdir()
        for rel in _SNAPSHOT_FILES:
            if (snapshot / rel.name).is_file():
                shutil.copy2(snapshot / rel.name, self.root / rel)
        if removed:
            logger.info("resume: removed %d files written after the last commit", removed)
        if self._progress.get("language_written"):
            self._dataset = None  # complete: reopened for writing only if new items come
            return
        self._dataset = LeRobotDataset.resume(self.repo_id, root=self.root, **self.dataset_kwargs)

    def _ensure_writable(self) -> LeRobotDataset:
        if self._dataset is None:
            if self._progress.get("language_written"):
                raise RuntimeError(
                    f"{self.root} is a finished conversion whose language columns are written; "
                    "new items cannot be appended to it: convert them into a new --root"
                )
            self._dataset = LeRobotDataset.resume(self.repo_id, root=self.root, **self.dataset_kwargs)
        return self._dataset

    def commit(self) -> None:
        """Close all open files and record what is on disk as the new restart point."""
        if self._dataset is None:
            return
        self._dataset.finalize()
        self._dataset = None
        progress = self._progress
        if self._pending:
            first = self._pending[0]["episode_index"]
            rel = (CONVERSION_DIR / f"episodes-{first:06d}.jsonl").as_posix()
            lines = [json.dumps(rec, default=_json_default) for rec in self._pending]
            _atomic_write_text(self.root / rel, "\n".join(lines) + "\n")
            progress["records"].append(rel)
            for rec in self._pending:
                progress["items"][rec["item_id"]] = rec["episode_index"]
                progress["episodes"] += 1
                progress["frames"] += rec["frames"]
            self._pending = []
        progress["commit"] += 1
        self._record_restart_point()

    def _record_restart_point(self) -> None:
        """Snapshot the metadata files, list the files on disk, then publish both atomically."""
        progress = self._progress
        snapshot = self.root / CONVERSION_DIR / f"snapshot-{progress['commit']:06d}"
        if snapshot.exists():
            shutil.rmtree(snapshot)
        snapshot.mkdir(parents=True)
        for rel in _SNAPSHOT_FILES:
            if (self.root / rel).is_file():
                shutil.copy2(self.root / rel, snapshot / rel.name)
        progress["files"] = self._list_files()
        _atomic_write_text(self.root / PROGRESS_FILE, json.dumps(progress))
        for old in (self.root / CONVERSION_DIR).glob("snapshot-*"):
            if old != snapshot:
                shutil.rmtree(old)

    # ── converting ────────────────────────────────────────────────────

    def records(self) -> Iterator[dict]:
        """The committed per-episode records (episode_index, item_id, frames, metadata, cot_rows)."""
        for rel in self._progress.get("records", []):
            with open(self.root / rel, encoding="utf-8") as f:
                for line in f:
                    if line.strip():
                        yield json.loads(line)

    def _write_episode(self, item: SourceItem) -> dict:
        """Add one item's frames and save it as an episode; returns its record."""
        dataset = self._ensure_writable()
        episode = item.load()
        n = 0
        try:
            for frame in prefetch(episode.frames):
                frame = dict(frame)
                frame["task"] = episode.task
                try:
                    dataset.add_frame(frame)
                except (ValueError, TypeError) as exc:  # LeRobot's feature validation
                    raise SourceError(item.path, f"frame {n} does not match the dataset features: {exc}") from None
                n += 1
            if n == 0:
                raise SourceError(item.path, "episode has no frames")
        except BaseException:
            if dataset.has_pending_frames():
                dataset.clear_episode_buffer()
            raise
        episode_index = dataset.meta.total_episodes
        dataset.save_episode()
        rows = []
        for row in episode.cot_rows:
            row = dict(row)
            if "frame_index" in row:
                idx = int(row.pop("frame_index"))
                if not 0 <= idx < n:
                    raise SourceError(item.path, f"CoT row for frame {idx} outside the episode's {n} frames")
                row["timestamp"] = idx / self.fps  # exactly LeRobot's frame timestamp
            rows.append(row)
        return {
            "episode_index": episode_index,
            "item_id": item.item_id,
            "frames": n,
            "metadata": episode.metadata,
            "cot_rows": rows,
        }

    def run(
        self,
        items: Iterable[SourceItem],
        skip_bad: bool = False,
        max_episodes: int | None = None,
        progress_bar: bool = True,
        summarize: Callable[[list[dict]], dict[str, Any]] | None = None,
    ) -> Summary:
        """Convert ``items`` (resuming if needed), write language columns and return the summary.

        ``max_episodes`` caps the dataset's total episode count. ``summarize`` turns all episode
        records into converter figures for the summary (e.g. the largest replay deviation).
        """
        from tqdm import tqdm

        self.open()
        summary = Summary(root=str(self.root))
        done = self._progress["items"]
        bar = tqdm(items, desc=f"converting {self.source_info.get('format')}", unit="ep", disable=not progress_bar)
        try:
            for item in bar:
                if max_episodes is not None and self._progress["episodes"] + len(self._pending) >= max_episodes:
                    break
                if item.item_id in done:
                    summary.already_done += 1
                    continue
                try:
                    record = self._write_episode(item)
                except SourceError as exc:
                    if not skip_bad:
                        raise
                    summary.skipped.append((item.item_id, str(exc)))
                    logger.warning("skipped %s: %s", item.item_id, exc)
                    continue
                self._pending.append(record)
                summary.episodes_written += 1
                summary.frames_written += record["frames"]
                bar.set_postfix(frames=summary.frames_written, skipped=len(summary.skipped))
                if len(self._pending) >= self.commit_every:
                    self.commit()
        finally:
            bar.close()
            # Whatever happened, keep the episodes already saved: the next run resumes after them.
            self.commit()
        records = list(self.records())
        self._finish(records)
        summary.episodes_total = self._progress["episodes"]
        summary.frames_total = self._progress["frames"]
        if summarize is not None:
            summary.notes.update(summarize(records))
        _atomic_write_text(self.root / CONVERSION_DIR / "summary.json", json.dumps(summary.as_dict(), indent=2))
        return summary

    def _finish(self, records: list[dict]) -> None:
        """Write the per-episode source sidecar and the language columns (once, after all frames)."""
        lines = [json.dumps({"episode_index": r["episode_index"], "item_id": r["item_id"], **r["metadata"]},
                            default=_json_default) for r in records]
        _atomic_write_text(self.root / SOURCE_EPISODES_FILE, "\n".join(lines) + ("\n" if lines else ""))
        rows_by_episode = {r["episode_index"]: r["cot_rows"] for r in records if r["cot_rows"]}
        if rows_by_episode and not self._progress.get("language_written"):
            from lerobot_mobilevla.data.language import write_cot_rows

            write_cot_rows(self.root, rows_by_episode)
            self._progress["language_written"] = True
        self._progress["commit"] += 1
        self._record_restart_point()


def push_to_hub(root: str | Path, repo_id: str, private: bool | None = None) -> None:
    """Upload a finished conversion (the dataset files, not the resume bookkeeping) to the Hub."""
    from lerobot_mobilevla.hub import push_dataset

    push_dataset(root, repo_id, ignore_patterns=HUB_IGNORE_PATTERNS, private=private)


@dataclass
class Conversion:
    """What a converter hands the CLI: the dataset layout plus the items to write."""

    fps: int
    features: dict[str, dict]
    source_info: dict[str, Any]
    items: Iterable[SourceItem]
    summarize: Callable[[list[dict]], dict[str, Any]] | None = None
    robot_type: str | None = None
