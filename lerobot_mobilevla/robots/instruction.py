"""Print the instruction of a sim scene, to pass as `lerobot-record --dataset.single_task`:

    python -m lerobot_mobilevla.robots.instruction --task go_to --seed 0

Same `--task` / `--seed` as `--robot.task` / `--robot.seed` of `--robot.type=mobilevla_sim` (no rendering).
"""

from __future__ import annotations

from lerobot_mobilevla.cli import docstring_parser
from lerobot_mobilevla.envs.gym_env import make_episode

from .configs import SIM_TASKS, check_sim_task


def scene_instruction(task: str, seed: int) -> str:
    """The instruction of the scene `mobilevla_sim` loads for `task` and `seed`."""
    check_sim_task(task)
    return make_episode("vln" if task == "vln" else "quard", task, seed).instruction


def main(argv: list[str] | None = None) -> None:
    parser = docstring_parser(__doc__)
    parser.add_argument("--task", default="go_to", choices=SIM_TASKS)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    print(scene_instruction(args.task, args.seed))


if __name__ == "__main__":
    main()
