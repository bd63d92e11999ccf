"""NaVILA-format video data (``annotations.json`` + frame folders) -> LeRobotDataset.

``<src>/annotations.json`` is a list of ``{video_id, q, a, frames}``: ``frames`` are image paths
relative to ``<src>`` (e.g. ``R2R/train/<id>/frame_<i>.jpg``; the last one is the current view),
``q`` the prompt holding the instruction, ``a`` the answer (``The next action is move forward 75 cm.``,
``turn left 30 degree``, ``stop``...). Records of one ``video_id`` become one episode with one frame
per record (its current view) ordered by the frame number; the answer is parsed by
``lerobot_mobilevla.cot`` into the action vector and kept as a ``cot_step`` row in canonical form
(empty think: NaVILA answers carry none), the source answer in ``meta/source_episodes.jsonl``.
"""

from __future__ import annotations

import re
from pathlib import Path

from . import features as F  # noqa: N812 (as torch.nn.functional as F)
from .decisions import Decision, Trajectory, camera_size, trajectory_item
from .errors import SourceError
from .jsonio import read_json, require
from .writer import Conversion, SourceItem, failed_item

_FRAME_NUMBER = re.compile(r"(\d+)(?=\.\w+$)")
_IMAGE_TOKEN = re.compile(r"<image>\s*")


def instruction_of(question: str) -> str:
    """The instruction inside a NaVILA prompt: image tokens removed, the quoted instruction if there is one."""
    text = _IMAGE_TOKEN.sub("", question).strip()
    quoted = re.search(r'"([^"]{3,})"', text)
    return (quoted.group(1) if quoted else text).strip()


def build(src: str | Path, image_size_wh: tuple[int, int] | None = None, fps: int | None = None,
          annotations: str = "annotations.json") -> Conversion:
    """Plan the conversion of a NaVILA-format folder ``src`` (with ``annotations.json``)."""
    src = Path(src)
    ann_path = src / annotations if src.is_dir() else src
    root = ann_path.parent
    records = read_json(ann_path)
    if not isinstance(records, list):
        raise SourceError(ann_path, f"expected a list of {{video_id, q, a, frames}} records, got {type(records).__name__}")
    trajectories: dict[str, Trajectory] = {}
    bad: list[SourceItem] = []
    for k, rec in enumerate(records):
        where = f"{ann_path} (record {k})"
        try:
            if not isinstance(rec, dict):
                raise SourceError(where, "record is not an object")
            video_id = str(require(rec, "video_id", where))
            question = require(rec, "q", where, str)
            answer = require(rec, "a", where, str)
            frames = require(rec, "frames", where, list)
            if not frames or not all(isinstance(f, str) for f in frames):
                raise SourceError(where, "field 'frames' should be a non-empty list of image paths")
        except SourceError as exc:
            bad.append(failed_item(f"{ann_path.name}#{k}", exc))
            continue
        number = _FRAME_NUMBER.search(frames[-1])
        step = float(number.group(1)) if number else float(k)
        traj = trajectories.setdefault(video_id, Trajectory(
            key=video_id, task=instruction_of(question), path=str(ann_path), images_root=root,
            metadata={"video_id": video_id, "question": question}))
        traj.decisions.append(Decision(step=step, image=frames[-1], think="", answer=answer, where=where))
    resize = image_size_wh is not None
    wh = camera_size(list(trajectories.values()), image_size_wh)
    features = {F.RGB_KEY: F.rgb_feature(wh[1], wh[0]), F.ACTION_KEY: F.action_feature()}
    items = bad + [trajectory_item(t, "cot_step", wh, resize) for t in trajectories.values()]
    source_info = {
        "format": "navila",
        "source": str(ann_path.resolve()),
        "images": True,
        "frames": "one frame per record (its last, current view), ordered by frame number",
        "answers": "parsed by lerobot_mobilevla.cot (NaVILA mapping: forward 0.5 m/s, turn pi/6 rad/s); "
                   "source text in source_episodes.jsonl",
    }
    return Conversion(fps=fps or 1, features=features, source_info=source_info, items=items)


def add_arguments(parser) -> None:
    """CLI options of the navila format."""
    parser.add_argument("--annotations", default="annotations.json", help="annotation file name inside --src")
    parser.add_argument("--image-size", help="resize frames to WxH (default: the first frame's size)")


def from_args(args) -> Conversion:
    """Build the conversion from parsed CLI arguments."""
    from .images import parse_size

    return build(args.src, image_size_wh=parse_size(args.image_size) if args.image_size else None, fps=args.fps,
                 annotations=args.annotations)
