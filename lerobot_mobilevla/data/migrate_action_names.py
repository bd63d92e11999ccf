"""Rename a dataset's action keys from the old `action_id` to `action_id.pos` (`ACTION_NAMES`), in place:

    python -m lerobot_mobilevla.data.migrate_action_names --root data/mobilevla_sim [--root other/dataset]

Datasets recorded or generated before the rename name their action `[x.vel, y.vel, theta.vel, action_id]`
(`LEGACY_ACTION_NAMES`); `lerobot-rollout` drops a robot action key that does not end in `.pos` / `.vel`, so
the action id became `action_id.pos`. Only the names in `meta/info.json` change (the values, statistics and
videos are the same); a dataset already migrated is left as it is. Training does not read the names, but
LeRobot's merge and `--resume` compare them with the robot's and with other datasets'.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

from lerobot_mobilevla.cli import docstring_parser
from lerobot_mobilevla.robots.sim_robot import ACTION_NAMES, LEGACY_ACTION_NAMES

INFO_FILE = "meta/info.json"
logger = logging.getLogger(__name__)


def action_names_of(root: Path) -> list[str] | None:
    """The `action` feature's names in the dataset at `root` (None when it has no `action`)."""
    info_path = Path(root) / INFO_FILE
    if not info_path.is_file():
        raise FileNotFoundError(f"{info_path}: no LeRobot dataset here (expected its {INFO_FILE})")
    names = json.loads(info_path.read_text()).get("features", {}).get("action", {}).get("names")
    return None if names is None else list(names)


def is_legacy(root: Path) -> bool:
    """Whether the dataset at `root` still names its action `LEGACY_ACTION_NAMES`."""
    return action_names_of(root) == list(LEGACY_ACTION_NAMES)


def legacy_message(root: Path) -> str:
    """What to run for a dataset at `root` with the old action names."""
    return (f"{root}: its action is named {list(LEGACY_ACTION_NAMES)}, the names before 'action_id' became "
            f"'action_id.pos'; rename them with: python -m lerobot_mobilevla.data.migrate_action_names --root {root}")


def migrate(root: Path) -> bool:
    """Rename the action names of the dataset at `root` to `ACTION_NAMES` -> whether anything changed.

    ValueError naming the file when its action names are neither the old nor the new ones."""
    info_path = Path(root) / INFO_FILE
    names = action_names_of(root)
    if names == list(ACTION_NAMES):
        return False
    if names != list(LEGACY_ACTION_NAMES):
        raise ValueError(f"{info_path}: features.action.names is {names}; expected the old {list(LEGACY_ACTION_NAMES)} "
                         f"(or the current {list(ACTION_NAMES)}): not a dataset of this project's action")
    info = json.loads(info_path.read_text())
    info["features"]["action"]["names"] = list(ACTION_NAMES)
    tmp = info_path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(info, indent=4))
    tmp.replace(info_path)
    return True


def main(argv: list[str] | None = None) -> None:
    parser = docstring_parser(__doc__)
    parser.add_argument("--root", type=Path, action="append", required=True, help="a dataset folder (repeatable)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    for root in args.root:
        try:
            changed = migrate(root)
        except (FileNotFoundError, ValueError) as exc:
            raise SystemExit(str(exc)) from exc
        print(f"{root}: action names {'renamed to' if changed else 'already'} {list(ACTION_NAMES)}")


if __name__ == "__main__":
    main()
