"""Episodes made of decision points: one frame per answered step (MobileVLA-CoT Step/Nav, NaVILA).

Text datasets give, per sample, the current camera image (plus history images that are earlier
samples' frames), the instruction and an answer. Samples of one trajectory become one LeRobot
episode with one frame per sample, in step order; the frame's ``action`` is the answer parsed by
``lerobot_mobilevla.cot`` and its text goes to the language columns in the canonical CoT form
(``cot.format_completion``), the source text kept in the episode's source metadata.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath, PureWindowsPath

import numpy as np

from . import features as F  # noqa: N812 (as torch.nn.functional as F)
from .errors import SourceError
from .images import read_image
from .writer import EpisodeData, SourceItem

_DRIVE = re.compile(r"^[A-Za-z]:")


def normalise_path(raw: str) -> PurePosixPath:
    """A path as written in the source (Windows ``C:\\a\\b.jpg`` or POSIX) as a POSIX path without drive."""
    text = str(raw).strip()
    if "\\" in text or _DRIVE.match(text):
        parts = PureWindowsPath(text).parts
        if parts and (parts[0].endswith("\\") or _DRIVE.match(parts[0])):
            parts = parts[1:]
        return PurePosixPath(*parts) if parts else PurePosixPath(".")
    return PurePosixPath(text)


def resolve_image(raw: str, images_root: Path, where: str) -> Path:
    """Find the file a source path means under ``images_root``.

    Relative paths are taken under ``images_root``; absolute ones (often another machine's) are
    tried as they are, then by their trailing parts under ``images_root``.
    """
    rel = normalise_path(raw)
    if rel.is_absolute() and Path(rel).is_file():
        return Path(rel)
    parts = rel.parts[1:] if rel.is_absolute() else rel.parts
    for k in range(len(parts)):
        candidate = images_root.joinpath(*parts[k:])
        if candidate.is_file():
            return candidate
    raise SourceError(where, f"missing frame: image {raw!r} not found under {images_root}")


@dataclass
class Decision:
    """One answered step as found in the source: its image path, think and answer text (parsed at load)."""

    step: float
    image: str
    think: str
    answer: str
    where: str
    extras: dict = field(default_factory=dict)  # per-step source fields kept in the metadata


@dataclass
class Trajectory:
    """Decisions of one trajectory (becomes one episode); images are resolved under ``images_root``."""

    key: str
    task: str
    path: str
    images_root: Path
    decisions: list[Decision] = field(default_factory=list)
    metadata: dict = field(default_factory=dict)


def parse_decision(think: str, answer: str, where: str) -> tuple[str, np.ndarray]:
    """The canonical completion and action vector for a source ``think`` and ``answer`` text.

    ``answer`` may be a whole completion, a canonical/JSON answer, a command list or a NaVILA
    sentence: anything ``cot.parse_completion`` reads. An unreadable answer is a SourceError.
    """
    from lerobot_mobilevla import cot

    parsed = cot.parse_completion(answer)
    if not parsed.ok:
        raise SourceError(where, f"answer does not parse as a command ({parsed.reason}): {answer[:120]!r}")
    think = (think or parsed.think or "").strip()
    vx, vy, wz = parsed.velocity
    return cot.format_completion(think, vx, vy, wz, parsed.action), parsed.as_vector()


def trajectory_item(traj: Trajectory, style: str, image_wh: tuple[int, int] | None, resize: bool) -> SourceItem:
    """The SourceItem writing ``traj`` as an episode; each decision's text is a ``style`` CoT row.

    ``image_wh`` None: the first frame sizes the episode (the dataset's camera size must match it).
    """

    def load() -> EpisodeData:
        decisions = sorted(traj.decisions, key=lambda d: d.step)
        steps = [d.step for d in decisions]
        if len(set(steps)) != len(steps):
            raise SourceError(traj.path, f"trajectory {traj.key!r} has repeated step numbers {steps}")
        parsed = [parse_decision(d.think, d.answer, d.where) for d in decisions]
        images = [resolve_image(d.image, traj.images_root, d.where) for d in decisions]

        def frames() -> Iterator[dict]:
            for image, (_, action) in zip(images, parsed, strict=False):
                yield {F.RGB_KEY: read_image(image, "RGB", image_wh, resize), F.ACTION_KEY: action}

        rows = [{"style": style, "frame_index": i, "content": text} for i, (text, _) in enumerate(parsed)]
        if style == "cot_episode":  # one episode-level row, active from the start
            rows = [{"style": style, "timestamp": 0.0, "content": parsed[0][0]}]
        metadata = {**traj.metadata, "key": traj.key, "steps": steps,
                    "source_answers": [d.answer for d in decisions], "images": [str(p) for p in images]}
        if any(d.extras for d in decisions):
            metadata["per_step"] = [d.extras for d in decisions]
        return EpisodeData(task=traj.task, frames=frames(), cot_rows=rows, metadata=metadata)

    return SourceItem(item_id=traj.key, path=traj.path, load=load)


def camera_size(trajectories: list[Trajectory], image_wh: tuple[int, int] | None) -> tuple[int, int]:
    """``image_wh`` if given, else the size of the first resolvable image."""
    from .images import image_size

    if image_wh is not None:
        return image_wh
    for traj in trajectories:
        for d in traj.decisions:
            try:
                return image_size(resolve_image(d.image, traj.images_root, d.where))
            except SourceError:
                continue
    raise SourceError(trajectories[0].path if trajectories else "<src>",
                      "no readable image to size the camera (pass --image-size WxH)")
