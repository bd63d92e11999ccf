"""R2R-CE and RxR-CE (VLN-CE episode files) -> LeRobotDataset, one episode per VLN episode.

Source layout (docs REFERENCE.md section 4): ``<src>/<split>/<split>.json.gz`` with
``<split>_gt.json.gz`` (R2R-CE), or ``<src>/<split>/<split>_<role>.json.gz`` with
``<split>_<role>_gt.json.gz`` (RxR-CE, role guide/follower). ``<src>`` may also be one split folder.

Each GT discrete action is replayed from the start pose in habitat's frame (y up, agent forward is
-z, quaternions xyzw): MOVE_FORWARD = 0.25 m along the heading, TURN_LEFT / TURN_RIGHT = +-15 deg
about +y, STOP = 0. The replayed positions after each forward step are compared with the GT
``locations`` in the horizontal plane (the height follows habitat's navmesh, which a replay cannot
know); the largest deviation is stored per episode and reported, and a replay that strays further
than ``max_deviation_m`` marks the episode bad. Stored positions are the simulator's (GT locations),
rotations the replayed ones (the GT has none). One frame per discrete
step (the pose before the step); its ``action`` is NaVILA's legged mapping of the step held for
0.5 s: forward 0.5 m/s, turn +-pi/6 rad/s, stop zeros -- hence ``fps`` = 2 (one step per frame).
Frames come from ``--frames <dir>/<episode_id>/frame_<i>.(jpg|png)`` when given; without them the
dataset holds trajectories and instructions only, and ``meta/mobilevla_source.json`` says so.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from . import features as F  # noqa: N812 (as torch.nn.functional as F)
from .errors import SourceError
from .images import image_size, read_image
from .jsonio import read_json, require
from .writer import Conversion, EpisodeData, SourceItem, failed_item

FORWARD_M = 0.25
TURN_RAD = math.radians(15.0)
STEP_S = 0.5  # NaVILA: each 25 cm / 15 deg step is a 0.5 s velocity command
FPS = 2  # one discrete step per frame
STOP, MOVE_FORWARD, TURN_LEFT, TURN_RIGHT = 0, 1, 2, 3
ACTION_NAMES = {STOP: "STOP", MOVE_FORWARD: "MOVE_FORWARD", TURN_LEFT: "TURN_LEFT", TURN_RIGHT: "TURN_RIGHT"}
MAX_STEPS = 500
RXR_ROLES = ("guide", "follower")


# ── habitat geometry (y up, forward -z, quaternions xyzw) ─────────────────


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of xyzw quaternions ``a * b``."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ]
    )


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate 3-vector ``v`` by unit xyzw quaternion ``q``."""
    u, w = q[:3], q[3]
    return v + 2.0 * np.cross(u, np.cross(u, v) + w * v)


def yaw_quat(angle_rad: float) -> np.ndarray:
    """Rotation of ``angle_rad`` about +y (a left turn for positive angles), xyzw."""
    return np.array([0.0, math.sin(angle_rad / 2), 0.0, math.cos(angle_rad / 2)])


def heading_of(q: np.ndarray) -> float:
    """Heading (rad) of the agent's forward axis about +y, 0 facing -z, left positive."""
    fwd = quat_rotate(q, np.array([0.0, 0.0, -1.0]))
    return math.atan2(-fwd[0], -fwd[2])


def replay(start_position, start_rotation, actions) -> tuple[np.ndarray, np.ndarray]:
    """Poses before each action: positions (T, 3) and rotations (T, 4) xyzw, T = len(actions) + 1."""
    pos = np.asarray(start_position, dtype=np.float64)
    rot = np.asarray(start_rotation, dtype=np.float64)
    rot = rot / np.linalg.norm(rot)
    positions, rotations = [pos.copy()], [rot.copy()]
    for a in actions:
        if a == MOVE_FORWARD:
            pos = pos + FORWARD_M * quat_rotate(rot, np.array([0.0, 0.0, -1.0]))
        elif a in (TURN_LEFT, TURN_RIGHT):
            rot = quat_multiply(rot, yaw_quat(TURN_RAD if a == TURN_LEFT else -TURN_RAD))
            rot = rot / np.linalg.norm(rot)
        positions.append(pos.copy())
        rotations.append(rot.copy())
    return np.stack(positions), np.stack(rotations)


def velocity_command(action: int) -> tuple[float, float, float, str]:
    """NaVILA's legged mapping of one discrete step: (vx m/s, vy m/s, wz rad/s, label)."""
    if action == MOVE_FORWARD:
        return FORWARD_M / STEP_S, 0.0, 0.0, "move"
    if action == TURN_LEFT:
        return 0.0, 0.0, TURN_RAD / STEP_S, "move"
    if action == TURN_RIGHT:
        return 0.0, 0.0, -TURN_RAD / STEP_S, "move"
    return 0.0, 0.0, 0.0, "stop"


# ── source files ──────────────────────────────────────────────────────────


def find_split_files(src: Path, variant: str, splits: list[str] | None, roles: list[str]) -> list[tuple[str, Path, Path]]:
    """``(split_name, episodes_file, gt_file)`` for every split (and RxR role) found under ``src``."""
    if not src.is_dir():
        raise SourceError(src, "source folder not found")
    split_dirs = [src] if any(src.glob("*.json.gz")) else sorted(p for p in src.iterdir() if p.is_dir())
    out = []
    for d in split_dirs:
        split = d.name
        if splits and split not in splits:
            continue
        stems = [split] if variant == "r2r" else [f"{split}_{role}" for role in roles]
        for stem in stems:
            ep_file = d / f"{stem}.json.gz"
            if ep_file.is_file():
                out.append((stem, ep_file, d / f"{stem}_gt.json.gz"))
    if not out:
        wanted = "<split>/<split>.json.gz" if variant == "r2r" else "<split>/<split>_<guide|follower>.json.gz"
        raise SourceError(src, f"no VLN-CE episode files found (expected {wanted}, splits={splits or 'any'})")
    return out


def _frame_path(frames_dir: Path, episode_id, i: int) -> Path:
    base = frames_dir / str(episode_id)
    for ext in ("jpg", "png", "jpeg"):
        p = base / f"frame_{i}.{ext}"
        if p.is_file():
            return p
    return base / f"frame_{i}.jpg"


def _episode_item(split: str, ep_file: Path, episode: dict, gt: dict, gt_file: Path, frames_dir: Path | None,
                  image_wh: tuple[int, int] | None, resize: bool, action_ids: dict[str, int],
                  max_deviation_m: float) -> SourceItem:
    where = f"{ep_file} (episode {episode.get('episode_id')})"
    item_id = f"{split}/{episode.get('episode_id')}"

    def load() -> EpisodeData:
        ep_id = require(episode, "episode_id", where)
        instruction = require(episode, "instruction", where, dict)
        text = require(instruction, "instruction_text", where, str).strip()
        start_pos = require(episode, "start_position", where, list)
        start_rot = require(episode, "start_rotation", where, list)
        if len(start_pos) != 3 or len(start_rot) != 4:
            raise SourceError(where, f"start_position must have 3 values and start_rotation 4 (xyzw), got "
                                     f"{len(start_pos)} and {len(start_rot)}")
        gt_ep = gt.get(str(ep_id))
        if gt_ep is None:
            raise SourceError(gt_file, f"no ground truth for episode_id {ep_id}")
        actions = require(gt_ep, "actions", f"{gt_file} (episode {ep_id})", list)
        locations = np.asarray(require(gt_ep, "locations", f"{gt_file} (episode {ep_id})", list), dtype=np.float64)
        if not actions or any(a not in ACTION_NAMES for a in actions):
            raise SourceError(gt_file, f"episode {ep_id}: actions must be a non-empty list of 0..3, got {actions[:10]}")
        if len(actions) > MAX_STEPS + 1:
            raise SourceError(gt_file, f"episode {ep_id}: {len(actions)} actions, more than VLN-CE's {MAX_STEPS}")
        n_forward = actions.count(MOVE_FORWARD)
        if locations.ndim != 2 or locations.shape != (n_forward + 1, 3):
            raise SourceError(gt_file, f"episode {ep_id}: expected {n_forward + 1} locations (forward steps + 1) of "
                                       f"3 values, got shape {tuple(locations.shape)}")
        replayed, rotations = replay(start_pos, start_rot, actions)
        after_forward = [0] + [i + 1 for i, a in enumerate(actions) if a == MOVE_FORWARD]
        # Horizontal (x, z) only: habitat snaps the height to the navmesh (stairs, slopes).
        deviation = float(np.linalg.norm((replayed[after_forward] - locations)[:, [0, 2]], axis=1).max())
        if deviation > max_deviation_m:
            raise SourceError(gt_file, f"episode {ep_id}: replaying its actions ends {deviation:.2f} m from the GT "
                                       f"locations (limit {max_deviation_m} m): actions and locations disagree")
        # The pose before step i: the simulator's position (GT location after the forward steps so
        # far) and the replayed rotation (turns are exact; the GT stores no rotations).
        n_before = np.cumsum([0] + [a == MOVE_FORWARD for a in actions])
        positions = locations[n_before]

        def frames() -> Iterator[dict]:
            for i, a in enumerate(actions):
                vx, vy, wz, label = velocity_command(a)
                frame = {
                    F.ACTION_KEY: np.array([vx, vy, wz, action_ids[label]], dtype=np.float32),
                    "vln.position": positions[i].astype(np.float32),
                    "vln.rotation": rotations[i].astype(np.float32),
                    "vln.heading": np.array([heading_of(rotations[i])], dtype=np.float32),
                    "vln.discrete_action": np.array([a], dtype=np.int64),
                }
                if frames_dir is not None:
                    frame[F.RGB_KEY] = read_image(_frame_path(frames_dir, ep_id, i), "RGB", image_wh, resize)
                yield frame

        goals = episode.get("goals") or [{}]
        metadata = {
            "split": split,
            "episode_id": ep_id,
            "trajectory_id": episode.get("trajectory_id"),
            "scene_id": episode.get("scene_id"),
            "start_position": start_pos,
            "start_rotation": start_rot,
            "goal_position": goals[0].get("position"),
            "goal_radius": goals[0].get("radius"),
            "geodesic_distance": (episode.get("info") or {}).get("geodesic_distance"),
            "reference_path": episode.get("reference_path"),
            "language": instruction.get("language", "en-US"),
            "instruction_id": instruction.get("instruction_id"),
            "num_actions": len(actions),
            "forward_steps": n_forward,
            "replay_max_deviation_m": deviation,
        }
        return EpisodeData(task=text, frames=frames(), metadata=metadata)

    return SourceItem(item_id=item_id, path=str(ep_file), load=load)


def build(src: str | Path, variant: str = "r2r", splits: list[str] | None = None, roles: list[str] | None = None,
          languages: list[str] | None = None, frames: str | Path | None = None,
          image_size_wh: tuple[int, int] | None = None, fps: int | None = None,
          max_deviation_m: float = 0.5) -> Conversion:
    """Plan the conversion of a VLN-CE dataset (``variant`` "r2r" or "rxr").

    An episode whose replay strays more than ``max_deviation_m`` (horizontally) from its GT
    locations is a bad item.
    """
    from lerobot_mobilevla import cot

    if variant not in ("r2r", "rxr"):
        raise ValueError(f"variant must be 'r2r' or 'rxr', got {variant!r}")
    if fps is not None and fps != FPS:
        raise ValueError(f"VLN-CE steps (0.25 m, 15 deg) are NaVILA's 0.5 s commands: one step per frame "
                         f"needs fps {FPS}, got --fps {fps}")
    roles = roles or list(RXR_ROLES)
    src = Path(src)
    frames_dir = Path(frames) if frames else None
    split_files = find_split_files(src, variant, splits, roles)
    action_ids = {label: cot.action_id(label) for label in ("move", "stop")}

    features: dict[str, dict] = {
        F.ACTION_KEY: F.action_feature(),
        "vln.position": F.vector_feature(["x", "y", "z"]),  # habitat world frame, metres, y up
        "vln.rotation": F.vector_feature(["qx", "qy", "qz", "qw"]),
        "vln.heading": F.vector_feature(["heading"]),  # rad about +y, 0 = facing -z, left positive
        "vln.discrete_action": F.vector_feature(["vlnce_action"], dtype="int64"),  # 0 stop 1 fwd 2 left 3 right
    }
    image_wh, resize = image_size_wh, image_size_wh is not None
    if frames_dir is not None:
        if not frames_dir.is_dir():
            raise SourceError(frames_dir, "frames folder not found")
        if image_wh is None:
            first = next((p for p in sorted(frames_dir.glob("*/frame_0.*"))), None)
            if first is None:
                raise SourceError(frames_dir, "no <episode_id>/frame_0.(jpg|png) found to size the camera")
            image_wh = image_size(first)
        features[F.RGB_KEY] = F.rgb_feature(image_wh[1], image_wh[0])

    def items() -> Iterator[SourceItem]:
        for split, ep_file, gt_file in split_files:
            try:
                data = read_json(ep_file)
                episodes = require(data, "episodes", ep_file, list)
                gt = read_json(gt_file)
                if not isinstance(gt, dict):
                    raise SourceError(gt_file, f"expected an object keyed by episode_id, got {type(gt).__name__}")
            except SourceError as exc:
                yield failed_item(f"{split}/*", exc)
                continue
            for episode in episodes:
                if not isinstance(episode, dict):
                    yield failed_item(f"{split}/?", SourceError(ep_file, "an episode entry is not an object"))
                    continue
                lang = (episode.get("instruction") or {}).get("language", "en-US")
                if languages and lang not in languages:
                    continue
                yield _episode_item(split, ep_file, episode, gt, gt_file, frames_dir, image_wh, resize, action_ids,
                                    max_deviation_m)

    source_info = {
        "format": f"{variant}_ce",
        "source": str(src.resolve()),
        "splits": [s for s, _, _ in split_files],
        "images": frames_dir is not None,
        "frames_source": str(frames_dir.resolve()) if frames_dir else None,
        "note": None if frames_dir else "no frames supplied: trajectories, actions and instructions only",
        "step": {"forward_m": FORWARD_M, "turn_deg": 15.0, "command_duration_s": STEP_S},
        "velocity_mapping": "NaVILA: forward 0.5 m/s, turn +-pi/6 rad/s, 0.5 s per step; stop = zeros",
        "frame_convention": "habitat: y up, agent forward -z, quaternions xyzw",
        "replay_tolerance_m": max_deviation_m,
        "languages": languages,
    }

    def summarize(records: list[dict]) -> dict:
        devs = [r["metadata"]["replay_max_deviation_m"] for r in records]
        worst = max(records, key=lambda r: r["metadata"]["replay_max_deviation_m"], default=None)
        return {
            "replay_max_deviation_m": max(devs) if devs else None,
            "replay_worst_episode": worst["item_id"] if worst else None,
            "images": "yes" if frames_dir else "no (trajectories + instructions only)",
        }

    return Conversion(fps=FPS, features=features, source_info=source_info, items=items(), summarize=summarize)


def add_arguments(parser) -> None:
    """CLI options of the r2r-ce / rxr-ce formats."""
    parser.add_argument("--splits", nargs="+", help="split folders to convert (default: all found)")
    parser.add_argument("--frames", help="folder of per-episode frames <episode_id>/frame_<i>.(jpg|png)")
    parser.add_argument("--image-size", help="resize frames to WxH (default: the first frame's size)")
    parser.add_argument("--max-deviation", type=float, default=0.5,
                        help="largest horizontal replay-vs-GT deviation (m) accepted (default 0.5)")
    parser.add_argument("--roles", nargs="+", choices=RXR_ROLES, help="RxR-CE: guide and/or follower files")
    parser.add_argument("--languages", nargs="+", help="RxR-CE: keep these languages (e.g. en-US hi-IN)")


def from_args(args, variant: str) -> Conversion:
    """Build the conversion from parsed CLI arguments."""
    from .images import parse_size

    return build(args.src, variant=variant, splits=args.splits, roles=args.roles, languages=args.languages,
                 frames=args.frames, image_size_wh=parse_size(args.image_size) if args.image_size else None,
                 fps=args.fps, max_deviation_m=args.max_deviation)
