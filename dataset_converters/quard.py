"""QUARD (QUART-Online raw layout) -> LeRobotDataset.

Source layout (docs REFERENCE.md section 3), 50 Hz::

    <src>/[sim_quadruped_data_v1|sim_quadruped_data_unload]/<task_folder>/<6-digit episode>/
        image/NNN.png   RGB (640x480 in the release)       depth/NNN.png   depth (see below)
        command/NNN.npy pickled dict of the commanded gait   action/NNN.npy  pickled proprioception dict
        info.csv        one row: urdf,instruction,traj_len,...,is_success

Every folder holding an ``info.csv`` is an episode. Pickles are read with the restricted unpickler
(:mod:`dataset_converters.safe_pickle`).

Written per frame (every ``50 / fps``-th step; the last step is always kept):

- ``observation.images.rgb``; ``observation.images.depth`` in metres (16-bit PNG: millimetres,
  ``--depth-scale`` m per unit; 8-bit PNG: linear over ``[0, --depth-max]`` m), with pinhole
  intrinsics from ``--camera-hfov`` (Isaac Gym's default 90 deg) at the stored size;
- ``observation.state`` = ``[vx, vy, wz, body_height, carrying]`` (the contract's sim state):
  ``body_linear_vel[0:2]``, ``body_angular_vel[2]``, ``body_pos[2]``, and carrying = 1 in unload
  episodes before their last step, else 0;
- ``action`` = ``[x_vel_cmd, y_vel_cmd, yaw_vel_cmd, action_id]`` (commands, m/s and rad/s).
  **Action label rule**: the terminate step (the episode's last step) is ``stop``, except in
  unload episodes where it is ``unload`` (the ball is dropped when the robot halts at the tray);
  every other step is ``crawl`` in crawl episodes and ``move`` otherwise;
- ``quard.command`` (12): QUARD's full command ``terminate, x_vel, y_vel, yaw_vel, body_height,
  step_frequency, gait_0..2, footswing_height, pitch, roll, stance_width`` (roll kept: nothing lost);
- ``quard.proprio`` (41): ``joint_pos(12), joint_vel(12), body_linear_vel(3), body_angular_vel(3),
  contact_states(4), body_pos(3), body_quat(4)``;
- ``task`` = the ``instruction`` of ``info.csv``; the rest of ``info.csv`` goes to the episode's
  source metadata.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from . import features as F  # noqa: N812 (as torch.nn.functional as F)
from .errors import SourceError
from .images import image_size, read_image
from .safe_pickle import load_pickled_npy
from .writer import Conversion, EpisodeData, SourceItem

SOURCE_FPS = 50
INFO_COLUMNS = (
    "urdf", "instruction", "traj_len", "body_height_cmd", "gait", "step freq", "footswing_height_cmd",
    "pitch_cmd", "roll_cmd", "stance_width_cmd", "speed", "obj_num", "tar_obj", "other_obj", "is_success",
)
TASK_TYPES = ("go_avoid", "go_through", "go_to", "crawl", "distinguish", "unload")
COMMAND_SCALARS = ("x_vel_cmd", "y_vel_cmd", "yaw_vel_cmd", "body_height_cmd", "step_frequency_cmd")
COMMAND_TAIL = ("footswing_height_cmd", "pitch_cmd", "roll_cmd", "stance_width_cmd")
GAIT_KEY = "gait "  # sic: QUARD's key has a trailing space
COMMAND_NAMES = ["terminate", "x_vel", "y_vel", "yaw_vel", "body_height", "step_frequency", "gait_0", "gait_1",
                 "gait_2", "footswing_height", "pitch", "roll", "stance_width"]
PROPRIO_PARTS = (("joint_pos", 12), ("joint_vel", 12), ("body_linear_vel", 3), ("body_angular_vel", 3),
                 ("contact_states", 4), ("body_pos", 3), ("body_quat", 4))
PROPRIO_NAMES = [f"{key}_{i}" for key, n in PROPRIO_PARTS for i in range(n)]
STATE_NAMES = ["vx", "vy", "wz", "body_height", "carrying"]


def task_type(task_folder: str) -> str:
    """``go_avoid_green_cube`` -> ``go_avoid`` (the QUARD task a folder belongs to)."""
    for t in TASK_TYPES:
        if task_folder == t or task_folder.startswith(t + "_"):
            return t
    raise SourceError(task_folder, f"task folder name does not start with one of {TASK_TYPES}")


def action_label(kind: str, terminal: bool) -> str:
    """The action label rule (module docstring)."""
    if terminal:
        return "unload" if kind == "unload" else "stop"
    return "crawl" if kind == "crawl" else "move"


def read_info(path: Path) -> dict[str, str]:
    """The one data row of an episode's ``info.csv``; every column of the QUARD header is required."""
    try:
        with open(path, newline="", encoding="utf-8") as f:
            rows = list(csv.DictReader(f))
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise SourceError(path, f"unreadable CSV ({exc})") from None
    if not rows:
        raise SourceError(path, "no data row under the header")
    missing = [c for c in INFO_COLUMNS if c not in rows[0]]
    if missing:
        raise SourceError(path, f"missing column(s) {missing}; expected the QUARD header {','.join(INFO_COLUMNS)}")
    return rows[0]


def _vector(d: dict, key: str, n: int, path: Path) -> np.ndarray:
    if key not in d:
        raise SourceError(path, f"missing key {key!r} (has {sorted(d)})")
    try:
        v = np.asarray(d[key], dtype=np.float32).reshape(-1)
    except (TypeError, ValueError):
        raise SourceError(path, f"key {key!r} is not numeric") from None
    if v.shape[0] != n:
        raise SourceError(path, f"key {key!r} has {v.shape[0]} values, expected {n}")
    return v


def read_command(path: Path, terminate: bool) -> np.ndarray:
    """QUARD's command dict -> the 13 values of ``COMMAND_NAMES``."""
    d = load_pickled_npy(path)
    if not isinstance(d, dict):
        raise SourceError(path, f"expected a pickled dict of commands, got {type(d).__name__}")
    head = [_vector(d, k, 1, path) for k in COMMAND_SCALARS]
    gait = _vector(d, GAIT_KEY, 3, path) if GAIT_KEY in d else _vector(d, "gait", 3, path)
    tail = [_vector(d, k, 1, path) for k in COMMAND_TAIL]
    return np.concatenate([np.array([float(terminate)], dtype=np.float32), *head, gait, *tail])


def read_proprio(path: Path) -> np.ndarray:
    """QUARD's proprioception dict -> the 41 values of ``PROPRIO_NAMES``."""
    d = load_pickled_npy(path)
    if not isinstance(d, dict):
        raise SourceError(path, f"expected a pickled dict of proprioception, got {type(d).__name__}")
    return np.concatenate([_vector(d, key, n, path) for key, n in PROPRIO_PARTS])


def depth_to_metres(raw: np.ndarray, path: Path, depth_scale: float, depth_max: float) -> np.ndarray:
    """16-bit PNG values * ``depth_scale`` (m), 8-bit values / 255 * ``depth_max`` (m); float32 (H, W, 1)."""
    if raw.ndim != 2:
        raise SourceError(path, f"depth PNG must have one channel, got shape {raw.shape}")
    if raw.dtype == np.uint8:
        metres = raw.astype(np.float32) * (depth_max / 255.0)
    else:
        metres = raw.astype(np.float32) * depth_scale
    return metres[..., None]


def _step_files(episode_dir: Path, sub: str, ext: str) -> dict[int, Path]:
    folder = episode_dir / sub
    if not folder.is_dir():
        raise SourceError(folder, f"missing folder '{sub}/' of the QUARD episode layout")
    out = {}
    for p in folder.glob(f"*.{ext}"):
        if p.stem.isdigit():
            out[int(p.stem)] = p
    return out


def _episode_item(episode_dir: Path, src: Path, stride: int, image_wh: tuple[int, int], resize: bool,
                  use_depth: bool, depth_scale: float, depth_max: float) -> SourceItem:
    item_id = episode_dir.relative_to(src).as_posix()

    def load() -> EpisodeData:
        from lerobot_mobilevla import cot

        info_path = episode_dir / "info.csv"
        info = read_info(info_path)
        kind = task_type(episode_dir.parent.name)
        images = _step_files(episode_dir, "image", "png")
        try:
            n_steps = int(float(info["traj_len"]))
        except ValueError:
            raise SourceError(info_path, f"traj_len must be an integer, got {info['traj_len']!r}") from None
        if n_steps <= 0:
            raise SourceError(info_path, f"traj_len must be positive, got {n_steps}")
        kept = list(range(0, n_steps, stride))
        if kept[-1] != n_steps - 1:
            kept.append(n_steps - 1)  # the terminate step is always kept

        def step_path(sub: str, i: int, ext: str) -> Path:
            return episode_dir / sub / f"{i:03d}.{ext}" if i < 1000 else episode_dir / sub / f"{i}.{ext}"

        def frames() -> Iterator[dict]:
            for j, i in enumerate(kept):
                terminal = j == len(kept) - 1
                rgb_path = images.get(i, step_path("image", i, "png"))
                command = read_command(step_path("command", i, "npy"), terminate=terminal)
                proprio = read_proprio(step_path("action", i, "npy"))
                label = action_label(kind, terminal)
                vx, vy, wz = (0.0, 0.0, 0.0) if label == "stop" else command[1:4]
                carrying = 1.0 if kind == "unload" and not terminal else 0.0
                lin, ang, pos = proprio[24:27], proprio[27:30], proprio[34:37]
                frame = {
                    F.RGB_KEY: read_image(rgb_path, "RGB", image_wh, resize),
                    F.STATE_KEY: np.array([lin[0], lin[1], ang[2], pos[2], carrying], dtype=np.float32),
                    F.ACTION_KEY: np.array([vx, vy, wz, cot.action_id(label)], dtype=np.float32),
                    "quard.command": command,
                    "quard.proprio": proprio,
                }
                if use_depth:
                    depth_path = step_path("depth", i, "png")
                    raw = read_image(depth_path, "depth", image_wh, resize)
                    frame[F.DEPTH_KEY] = depth_to_metres(raw, depth_path, depth_scale, depth_max)
                yield frame

        metadata = {"task_folder": episode_dir.parent.name, "task_type": kind, "source_steps": n_steps,
                    "kept_steps": kept[:3] + ["..."] + kept[-2:] if len(kept) > 5 else kept,
                    "info": {k: info[k] for k in INFO_COLUMNS}}
        return EpisodeData(task=info["instruction"].strip(), frames=frames(), metadata=metadata)

    return SourceItem(item_id=item_id, path=str(episode_dir), load=load)


def build(src: str | Path, fps: int | None = None, image_size_wh: tuple[int, int] | None = None,
          use_depth: bool = True, depth_scale: float = 0.001, depth_max: float = 10.0,
          camera_hfov_deg: float = 90.0) -> Conversion:
    """Plan the conversion of a QUARD tree at ``src`` to ``fps`` (a divisor of 50; default 10)."""
    src = Path(src)
    fps = fps or 10
    if fps <= 0 or SOURCE_FPS % fps:
        raise ValueError(f"--fps must divide QUARD's {SOURCE_FPS} Hz (1, 2, 5, 10, 25, 50), got {fps}")
    if not src.is_dir():
        raise SourceError(src, "source folder not found")
    episode_dirs = sorted(p.parent for p in src.rglob("info.csv"))
    if not episode_dirs:
        raise SourceError(src, "no QUARD episodes found (folders <task>/<episode>/ with info.csv)")
    resize = image_size_wh is not None
    if image_size_wh is None:
        first = episode_dirs[0] / "image" / "000.png"
        image_size_wh = image_size(first)
    w, h = image_size_wh
    fx = w / (2.0 * math.tan(math.radians(camera_hfov_deg) / 2.0))
    intrinsics = {"fx": fx, "fy": fx, "cx": w / 2.0, "cy": h / 2.0}
    features = {
        F.RGB_KEY: F.rgb_feature(h, w),
        F.STATE_KEY: F.vector_feature(STATE_NAMES),
        F.ACTION_KEY: F.action_feature(),
        "quard.command": F.vector_feature(COMMAND_NAMES),
        "quard.proprio": F.vector_feature(PROPRIO_NAMES),
    }
    if use_depth:
        features[F.DEPTH_KEY] = F.depth_feature(h, w, intrinsics)
    stride = SOURCE_FPS // fps
    items = (_episode_item(d, src, stride, image_size_wh, resize, use_depth, depth_scale, depth_max)
             for d in episode_dirs)
    source_info = {
        "format": "quard",
        "source": str(src.resolve()),
        "source_fps": SOURCE_FPS,
        "fps": fps,
        "images": True,
        "depth": use_depth,
        "depth_decoding": f"16-bit PNG * {depth_scale} m; 8-bit PNG / 255 * {depth_max} m",
        "camera_hfov_deg": camera_hfov_deg,
        "action_label_rule": "last (terminate) step: stop (unload episodes: unload); other steps: crawl in "
                             "crawl episodes, move otherwise",
    }

    def summarize(records: list[dict]) -> dict:
        kinds: dict[str, int] = {}
        for r in records:
            kinds[r["metadata"]["task_type"]] = kinds.get(r["metadata"]["task_type"], 0) + 1
        return {"episodes_per_task": kinds, "downsampling": f"{SOURCE_FPS} Hz -> {fps} Hz (every {stride})"}

    return Conversion(fps=fps, features=features, source_info=source_info, items=items, summarize=summarize,
                      robot_type="quadruped")


def add_arguments(parser) -> None:
    """CLI options of the quard format."""
    parser.add_argument("--image-size", help="resize RGB and depth to WxH (default: the first frame's size)")
    parser.add_argument("--no-depth", action="store_true", help="leave the depth camera out")
    parser.add_argument("--depth-scale", type=float, default=0.001, help="metres per 16-bit depth unit (0.001)")
    parser.add_argument("--depth-max", type=float, default=10.0, help="metres at 8-bit depth value 255 (10)")
    parser.add_argument("--camera-hfov", type=float, default=90.0, help="horizontal field of view, deg (90)")


def from_args(args) -> Conversion:
    """Build the conversion from parsed CLI arguments."""
    from .images import parse_size

    return build(args.src, fps=args.fps, image_size_wh=parse_size(args.image_size) if args.image_size else None,
                 use_depth=not args.no_depth, depth_scale=args.depth_scale, depth_max=args.depth_max,
                 camera_hfov_deg=args.camera_hfov)
