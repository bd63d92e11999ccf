"""MobileVLA-CoT Episode / Step / Nav JSONL -> LeRobotDataset with the CoT in the language columns.

One record per line. Fields read (the first present wins):

- instruction: ``instruction`` | ``task`` | ``question``
- images: ``images`` (list; the last is the current view) | ``image``; Windows paths are normalised
  and resolved under ``--images-root`` (default: the JSONL file's folder)
- think: ``think`` | ``reasoning``, else the ``<think>`` of ``response_raw``
- answer: ``action`` | ``action_label`` | ``answer`` | ``response`` | ``response_raw`` -- any form
  ``lerobot_mobilevla.cot`` parses (canonical JSON, command lists, NaVILA sentences, labels)
- step: ``timestep`` | ``step``; trajectory: ``episode_id`` | ``trajectory_id``, else
  ``scene_id`` + instruction. Nav also keeps ``geodesic_distance`` and ``current_heading_rad``.

Step and Nav records of one trajectory become one episode, one frame per record in step order,
with a ``cot_step`` (Step) or ``cot_nav`` (Nav) row per frame. An Episode record is one episode
whose frames are its images, with one ``cot_episode`` row; its frames all carry the episode answer's
command (the subset has no per-step ground truth). Answers are stored in the canonical CoT form; the
source text is kept in ``meta/source_episodes.jsonl``.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

from . import features as F  # noqa: N812 (as torch.nn.functional as F)
from .decisions import Decision, Trajectory, camera_size, trajectory_item
from .errors import SourceError
from .jsonio import iter_jsonl
from .writer import Conversion, SourceItem, failed_item

SUBSETS = {"episode": "cot_episode", "step": "cot_step", "nav": "cot_nav"}
NAV_EXTRAS = ("scene_id", "geodesic_distance", "current_heading_rad")


def _first(record: dict, *keys: str):
    for k in keys:
        if record.get(k) not in (None, "", []):
            return record[k]
    return None


def detect_subset(path: Path) -> str:
    """``episode`` / ``step`` / ``nav`` from a file name like ``MobileVLA-CoT-Nav.jsonl``."""
    found = [s for s in SUBSETS if s in path.stem.lower()]
    if len(found) != 1:
        raise SourceError(path, f"cannot tell the subset from the file name; pass --subset {'|'.join(SUBSETS)}")
    return found[0]


def _think_and_answer(record: dict, where: str) -> tuple[str, str]:
    from lerobot_mobilevla import cot

    raw = _first(record, "response_raw", "response")
    think = _first(record, "think", "reasoning")
    if think is None and isinstance(raw, str):
        think = cot.parse_completion(raw).think or None
    answer = _first(record, "action", "action_label", "answer")
    if answer is None:
        answer = raw
    if not isinstance(answer, str):
        if answer is None:
            raise SourceError(where, "no answer: expected one of action, action_label, answer, response, response_raw")
        import json

        answer = json.dumps(answer)  # a list / dict answer: the parser reads its JSON
    if think is None and raw is not None and raw != answer:
        think = str(raw)
    return str(think or ""), answer


def _records(path: Path, subset: str, images_root: Path) -> Iterator[tuple[str, Trajectory | SourceError, Decision | None]]:
    for lineno, rec in iter_jsonl(path):
        where = f"{path}:{lineno}"
        if isinstance(rec, SourceError):
            yield f"{path.name}:{lineno}", rec, None
            continue
        try:
            instruction = _first(rec, "instruction", "task", "question")
            if not isinstance(instruction, str):
                raise SourceError(where, "missing field 'instruction' (or task / question)")
            images = _first(rec, "images", "image")
            images = [images] if isinstance(images, str) else images
            if not images or not all(isinstance(i, str) for i in images):
                raise SourceError(where, "missing field 'images': expected a list of image paths (or 'image')")
            think, answer = _think_and_answer(rec, where)
        except SourceError as exc:
            yield f"{path.name}:{lineno}", exc, None
            continue
        extras = {k: rec[k] for k in NAV_EXTRAS if k in rec}
        if subset == "episode":
            key = str(_first(rec, "episode_id", "trajectory_id", "id") or f"{path.name}:{lineno}")
            traj = Trajectory(key=key, task=instruction.strip(), path=where, images_root=images_root,
                              metadata={"subset": subset, **extras})
            traj.decisions = [Decision(step=i, image=img, think=think, answer=answer, where=where)
                              for i, img in enumerate(images)]
            yield key, traj, None
            continue
        key = _first(rec, "episode_id", "trajectory_id")
        key = str(key) if key is not None else f"{rec.get('scene_id', '')}|{instruction.strip()}"
        step = _first(rec, "timestep", "step")
        try:
            step = float(step) if step is not None else float(lineno)
        except (TypeError, ValueError):
            yield f"{path.name}:{lineno}", SourceError(where, f"timestep must be a number, got {step!r}"), None
            continue
        traj = Trajectory(key=key, task=instruction.strip(), path=str(path), images_root=images_root,
                          metadata={"subset": subset, "scene_id": rec.get("scene_id")})
        yield key, traj, Decision(step=step, image=images[-1], think=think, answer=answer, where=where, extras=extras)


def build(src: str | Path, subset: str | None = None, images_root: str | Path | None = None,
          image_size_wh: tuple[int, int] | None = None, fps: int | None = None) -> Conversion:
    """Plan the conversion of one MobileVLA-CoT JSONL file (or every ``*.jsonl`` of a folder, one subset)."""
    src = Path(src)
    files = sorted(src.glob("*.jsonl")) if src.is_dir() else [src]
    if not files or not files[0].is_file():
        raise SourceError(src, "no JSONL file found")
    subset = subset or detect_subset(files[0])
    if subset not in SUBSETS:
        raise ValueError(f"--subset must be one of {list(SUBSETS)}, got {subset!r}")
    trajectories: dict[str, Trajectory] = {}
    bad: list[SourceItem] = []
    for path in files:
        root = Path(images_root) if images_root else path.parent
        for key, template, decision in _records(path, subset, root):
            if isinstance(template, SourceError):
                bad.append(failed_item(key, template))
                continue
            traj = trajectories.setdefault(key, template)
            if subset == "episode" and traj is not template:
                bad.append(failed_item(f"{key}@{template.path}",
                                       SourceError(template.path, f"episode_id {key!r} repeats an earlier record")))
            elif decision is not None:
                traj.decisions.append(decision)
    resize = image_size_wh is not None
    wh = camera_size(list(trajectories.values()), image_size_wh)
    features = {F.RGB_KEY: F.rgb_feature(wh[1], wh[0]), F.ACTION_KEY: F.action_feature()}
    items = bad + [trajectory_item(t, SUBSETS[subset], wh, resize) for t in trajectories.values()]
    source_info = {
        "format": f"mobilevla_cot_{subset}",
        "source": [str(f.resolve()) for f in files],
        "images": True,
        "cot_style": SUBSETS[subset],
        "answers": "normalised to the canonical CoT form (lerobot_mobilevla.cot); source text in source_episodes.jsonl",
        "frames": "one frame per record (decision point), in timestep order" if subset != "episode"
                  else "the record's images; every frame carries the episode answer's command",
    }
    return Conversion(fps=fps or 2, features=features, source_info=source_info, items=items)


def add_arguments(parser) -> None:
    """CLI options of the mobilevla-cot format."""
    parser.add_argument("--subset", choices=list(SUBSETS), help="default: from the file name")
    parser.add_argument("--images-root", help="folder the records' image paths are relative to (default: the file's)")
    parser.add_argument("--image-size", help="resize frames to WxH (default: the first image's size)")


def from_args(args) -> Conversion:
    """Build the conversion from parsed CLI arguments."""
    from .images import parse_size

    return build(args.src, subset=args.subset, images_root=args.images_root,
                 image_size_wh=parse_size(args.image_size) if args.image_size else None, fps=args.fps)
