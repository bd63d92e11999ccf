"""The CoT data engine: a teacher VLM writes step-level CoT for a converted dataset, rules filter it.

The paper's pipeline (section 3.2: Gemini-2.5-Flash, structured prompt, rule-based filter), pluggable:

1. per sampled frame, a structured prompt: ``cot.build_user_prompt`` (instruction, the required
   ``<think>/<answer>`` format, the action space), the state-action history of the last frames, the
   command the robot executed next (so the reasoning explains the ground truth; ``--no-reveal-action``
   to leave it out), and the RGB frames (current plus history) and the depth map as images;
2. the teacher answers: an OpenAI-compatible endpoint (base URL / key from the environment) or a
   local transformers VLM;
3. ``cot.verify_completion`` applies the rules: tags present and ordered, answer parses, action in the
   space, numbers finite and within limits, velocity within ``--velocity-tol`` of the executed one and
   the same action;
4. accepted answers go to the ``language_events`` column (style ``cot_step``, the frame's timestamp)
   through ``write_cot_rows`` (existing rows kept); ``meta/cot_engine/accepted.jsonl`` records which
   teacher wrote each, ``meta/cot_engine/rejected.jsonl`` every rejected sample with its reason.

Only training splits are annotated (the split comes from ``meta/mobilevla_source.json`` or
``--split``); anything else needs ``--allow-non-train``.
"""

from __future__ import annotations

import json
import sys
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import PIL.Image

from . import features as F  # noqa: N812 (as torch.nn.functional as F)
from .teachers import OpenAIChatTeacher, Teacher, TeacherError, TransformersTeacher
from .writer import SOURCE_INFO_FILE

REPORT_DIR = Path("meta") / "cot_engine"
SYSTEM_PROMPT = (
    "You annotate quadruped-robot navigation data. Given the instruction, camera views, depth and the recent "
    "state-action history, explain step by step what the robot sees and why it issues its next command, then "
    "give that command. Reply with exactly <think>...</think><answer>{...}</answer> and nothing else."
)
DEPTH_VIEW_MAX_M = 10.0  # depth shown to the teacher as grey levels over [0, 10] m


def training_splits_only(root: Path, splits: list[str] | None, allow_non_train: bool) -> list[str]:
    """The dataset's splits, refusing anything but training splits unless ``allow_non_train``."""
    if splits is None:
        info_path = root / SOURCE_INFO_FILE
        info = json.loads(info_path.read_text()) if info_path.is_file() else {}
        splits = info.get("splits")
    if not splits:
        raise ValueError(f"{root}: the dataset's split is unknown; pass --split (only training splits are "
                         "annotated, per the paper)")
    others = [s for s in splits if not str(s).lower().startswith("train")]
    if others and not allow_non_train:
        raise ValueError(f"{root}: split(s) {others} are not training splits; the engine annotates training "
                         "splits only (pass --allow-non-train to override)")
    return list(splits)


def _to_pil(chw) -> PIL.Image.Image:
    arr = np.asarray(chw.permute(1, 2, 0).numpy() * 255.0).clip(0, 255).astype(np.uint8)
    return PIL.Image.fromarray(arr)


def _depth_to_pil(depth_m) -> PIL.Image.Image:
    arr = np.asarray(depth_m.numpy())[0]
    return PIL.Image.fromarray((np.clip(arr / DEPTH_VIEW_MAX_M, 0, 1) * 255).astype(np.uint8), mode="L")


def build_prompt(task: str, history: list[str], executed: str | None) -> str:
    """The user text of one sample (images travel as separate blocks)."""
    from lerobot_mobilevla import cot

    parts = [cot.build_user_prompt(task)]
    if history:
        parts.append("State-action history (oldest first):\n" + "\n".join(history))
    parts.append(f"Images: the current RGB view last among the RGB views; depth as grey levels over "
                 f"0-{DEPTH_VIEW_MAX_M:g} m (darker is nearer).")
    if executed is not None:
        parts.append(f"The command the robot executed next: {executed}. Explain why, and answer with exactly it.")
    return "\n\n".join(parts)


def annotate(root: str | Path, repo_id: str, teacher: Teacher, splits: list[str] | None = None,
             allow_non_train: bool = False, every: int = 1, max_samples: int | None = None, history: int = 4,
             history_frames: int = 1, velocity_tol: float = 0.15, reveal_action: bool = True,
             progress_bar: bool = False) -> dict[str, Any]:
    """Run the engine on the dataset at ``root``; returns the summary (also printed by the CLI)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_mobilevla import cot
    from lerobot_mobilevla.data.language import write_cot_rows

    root = Path(root)
    splits = training_splits_only(root, splits, allow_non_train)
    ds = LeRobotDataset(repo_id, root=root, depth_output_unit="m")
    has_rgb, has_depth = F.RGB_KEY in ds.meta.features, F.DEPTH_KEY in ds.meta.features
    has_state = F.STATE_KEY in ds.meta.features
    report_dir = root / REPORT_DIR
    report_dir.mkdir(parents=True, exist_ok=True)
    rows_by_episode: dict[int, list[dict]] = {}
    rejected: list[dict] = []
    accepted: list[dict] = []
    samples = 0
    table = ds.hf_dataset.with_format("numpy")[:]
    episode_of = table["episode_index"]
    from tqdm import tqdm

    for ep in tqdm(range(ds.num_episodes), desc="annotating", unit="ep", disable=not progress_bar):
        indices = np.flatnonzero(episode_of == ep)
        cache: dict[int, dict] = {}

        def frame(k: int, cache: dict = cache, indices: np.ndarray = indices) -> dict:  # each frame decoded once
            if k not in cache:
                cache[k] = ds[int(indices[k])]
            return cache[k]

        for j in range(0, len(indices), every):
            if max_samples is not None and samples >= max_samples:
                break
            samples += 1
            item = frame(j)
            action = item["action"].numpy()
            label = cot.action_label(float(action[3]))
            executed = cot.format_answer(float(action[0]), float(action[1]), float(action[2]), label)
            lines = []
            for k in range(max(0, j - history), j):
                past = frame(k)
                a = past["action"].numpy()
                state = f" state={np.round(past[F.STATE_KEY].numpy(), 2).tolist()}" if has_state else ""
                lines.append(f"t-{j - k}:{state} command={cot.format_answer(a[0], a[1], a[2], cot.action_label(a[3]))}")
            images = []
            if has_rgb:
                for k in range(max(0, j - history_frames), j):
                    images.append(_to_pil(frame(k)[F.RGB_KEY]))
                images.append(_to_pil(item[F.RGB_KEY]))
            if has_depth:
                images.append(_depth_to_pil(item[F.DEPTH_KEY]))
            prompt = build_prompt(item["task"], lines, executed if reveal_action else None)
            where = {"episode_index": ep, "frame_index": int(item["frame_index"]), "teacher": teacher.name}
            try:
                text = teacher.complete(SYSTEM_PROMPT, prompt, images)
            except TeacherError as exc:
                rejected.append({**where, "reason": f"teacher error: {exc}", "text": None})
                continue
            ok, reason = cot.verify_completion(text.strip(), gt_velocity=action[:3], gt_action=label,
                                               velocity_tol=velocity_tol)
            if not ok:
                rejected.append({**where, "reason": reason, "text": text[:4000]})
                continue
            timestamp = float(item["timestamp"])
            rows_by_episode.setdefault(ep, []).append({"style": "cot_step", "timestamp": timestamp,
                                                       "content": text.strip()})
            accepted.append({**where, "timestamp": timestamp})
    if rows_by_episode:
        write_cot_rows(root, rows_by_episode, append=True)
    for name, records in (("accepted.jsonl", accepted), ("rejected.jsonl", rejected)):
        with open(report_dir / name, "a", encoding="utf-8") as f:
            for rec in records:
                f.write(json.dumps(rec) + "\n")
    return {
        "dataset": str(root), "splits": splits, "teacher": teacher.name, "samples": samples,
        "accepted": len(accepted), "rejected": len(rejected),
        "rejected_by_reason": dict(Counter(r["reason"].split(":")[0] for r in rejected)),
        "report": str(report_dir / "rejected.jsonl"),
    }


def add_arguments(parser) -> None:
    """CLI options of ``annotate``."""
    parser.add_argument("--root", required=True, help="a converted LeRobotDataset folder")
    parser.add_argument("--repo-id", required=True)
    parser.add_argument("--teacher", choices=("openai", "transformers"), required=True)
    parser.add_argument("--model", required=True, help="model name at the endpoint, or a local model folder")
    parser.add_argument("--base-url-env", default="MOBILEVLA_TEACHER_BASE_URL",
                        help="environment variable holding the endpoint's base URL (…/v1)")
    parser.add_argument("--api-key-env", default="MOBILEVLA_TEACHER_API_KEY",
                        help="environment variable holding the API key (never printed)")
    parser.add_argument("--split", nargs="+", help="the dataset's split(s), if its metadata does not say")
    parser.add_argument("--allow-non-train", action="store_true", help="annotate non-training splits too")
    parser.add_argument("--every", type=int, default=1, help="annotate every N-th frame of each episode")
    parser.add_argument("--max-samples", type=int, help="stop after this many samples")
    parser.add_argument("--history", type=int, default=4, help="past steps listed in the prompt")
    parser.add_argument("--history-frames", type=int, default=1, help="past RGB frames sent as images")
    parser.add_argument("--velocity-tol", type=float, default=0.15, help="per-component tolerance vs the executed command")
    parser.add_argument("--no-reveal-action", action="store_true", help="do not tell the teacher the executed command")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def main(args) -> int:
    """Entry point of ``python -m dataset_converters annotate``."""
    try:
        if args.teacher == "openai":
            teacher: Teacher = OpenAIChatTeacher(args.model, base_url_env=args.base_url_env,
                                                 api_key_env=args.api_key_env)
        else:
            teacher = TransformersTeacher(args.model)
        summary = annotate(args.root, args.repo_id, teacher, splits=args.split, allow_non_train=args.allow_non_train,
                           every=args.every, max_samples=args.max_samples, history=args.history,
                           history_frames=args.history_frames, velocity_tol=args.velocity_tol,
                           reveal_action=not args.no_reveal_action, progress_bar=not args.no_progress)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(summary, indent=2))
    return 0
