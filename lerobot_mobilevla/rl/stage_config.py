"""The GRPO stage's settings, typed (draccus dataclasses, LeRobot's config style).

`StageConfig` holds the inputs and outputs, the mode and one sub-config per mode (`offline`, `episodes`), the new
adapter (`lora`), the loop's hyper-parameters (`grpo`, `grpo.GRPOConfig`) and the soup recipe (`rounds`,
`runs_per_round`). `python -m lerobot_mobilevla.rl.stage --help` lists every field with its default; a field is
set as `--grpo.learning_rate=1e-4` or from a JSON file (`--config_path=...`, a preset's "grpo" section). Options
measured null or harmful were removed (docs/EXPERIMENTS.md); naming one is refused with the git tag that keeps
it (`REMOVED`).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .grpo import GRPOConfig

MODES = ("offline", "episodes")
OFFLINE_REWARDS = ("movement", "action", "format")  # `rewards.REWARD_FUNCTIONS`, in log order
EPISODE_REWARDS = ("success", "progress", "format")  # `episodes.EPISODE_REWARD_FUNCTIONS`, in log order
REMOVED_TAG = "grpo-research-options"

#: What left the package (key path, mode or reward name -> what it was); the tag keeps its code.
REMOVED = {
    "online": "the online mode (one-decision rollouts)",
    "visited": "the visited mode (GRPO at the policy's own states, labelled by the expert)",
    "mixed": "the mixed mode (offline and visited steps in turn)",
    "trainable": "trainable 'all' (GRPO on every weight; the adapter is the only trainable part now)",
    "grpo.num_iterations": "num_iterations > 1 (several clipped updates per generation batch; one update now, TRL's default)",
    "grpo.loss_tokens": "loss_tokens (the loss on the answer tokens only)",
    "episodes.near_stop_scale_m": "the near_stop reward's length scale",
    "episodes.only_target_in_view": "only_target_in_view (visited and mixed modes)",
    "episodes.deciding_states_first": "deciding_states_first (visited mode)",
    "episodes.starts_per_episode": "starts_per_episode (visited mode)",
    "episodes.rollout_temperature": "rollout_temperature (visited mode)",
    "failed_stop": "the failed_stop reward",
    "stop_choice": "the stop_choice reward",
    "near_stop": "the near_stop reward",
    "stated_distance": "the stated_distance reward",
    "stated_bearing": "the stated_bearing reward",
}


def removed_message(where: str, name: str) -> str:
    """The refusal of a removed option `name`, found at `where`."""
    return (f"{where}: {REMOVED[name]} was removed from the package (measured null or harmful, docs/EXPERIMENTS.md); "
            f"its code is on the git tag {REMOVED_TAG}")


def _check_rewards(where: str, rewards: list[str], weights: dict[str, float], names: tuple[str, ...]) -> None:
    for name in [*rewards, *weights]:
        if name in REMOVED:
            raise ValueError(removed_message(f"{where}.rewards", name))
    if not rewards or any(name not in names for name in rewards):
        raise ValueError(f"{where}.rewards={rewards!r}: expected a non-empty list of {list(names)}")
    if any(name not in names for name in weights):
        raise ValueError(f"{where}.reward_weights={weights!r}: expected names from {list(names)}")


@dataclass
class OfflineConfig:
    """The offline mode (the paper's): prompts and ground truth from the dataset's step-level frames, rewarded by
    movement (velocity cosine), action (discrete action match) and format."""

    dataset_root: str | None = None  # the LeRobotDataset root (train.py sets it)
    repo_id: str | None = None  # its repo id (train.py sets it)
    rewards: list[str] = field(default_factory=lambda: list(OFFLINE_REWARDS))  # the rewards that count (the others are logged only)
    reward_weights: dict[str, float] = field(default_factory=dict)  # {reward: weight}, 1 each by default

    def __post_init__(self) -> None:
        _check_rewards("offline", self.rewards, self.reward_weights, OFFLINE_REWARDS)


@dataclass
class EpisodesConfig:
    """The episodes mode: each group N whole sampled episodes from one seeded start in the MuJoCo world, rewarded
    by the episode's success and progress and the answers' format (`episodes.py`); start i is episode grpo.seed + i."""

    suite: str = "quard"  # "quard" or "vln"
    task: str = "go_to"  # a QUARD task, a comma-separated list or "all" (taken in turn start by start)
    hold_steps: int = 5  # control steps each decision is held for (0.5 s at 10 fps)
    max_decisions: int = 60  # decisions an episode lasts at most (x 5 steps = 30 s at 10 fps; VLN needs 120)
    decisions_per_episode: int = 4  # decisions of each episode drawn as loss rows
    keep_last_decision: bool = False  # an episode that ended with a stop gives that stop as its first row
    image_size: int | None = None  # rendered RGB size (None: the policy's RGB feature size)
    rewards: list[str] = field(default_factory=lambda: list(EPISODE_REWARDS))  # the rewards that count (the others are logged only)
    reward_weights: dict[str, float] = field(default_factory=dict)  # {reward: weight}, 1 each by default

    def __post_init__(self) -> None:
        for name in ("hold_steps", "max_decisions", "decisions_per_episode"):
            if getattr(self, name) < 1:
                raise ValueError(f"episodes.{name}={getattr(self, name)!r}: expected an integer >= 1")
        if not self.tasks:  # also validates the task names
            raise ValueError(f"episodes.task={self.task!r}: expected a QUARD task, a comma-separated list or 'all'")
        _check_rewards("episodes", self.rewards, self.reward_weights, EPISODE_REWARDS)

    @property
    def tasks(self) -> tuple[str, ...]:
        """The tasks the starts cycle through (("vln",) for the VLN suite)."""
        from lerobot_mobilevla.envs.quard import QUARD_TASKS, check_task

        if self.suite == "vln":
            return ("vln",)
        if self.task == "all":
            return QUARD_TASKS
        try:
            return tuple(check_task(t.strip()) for t in self.task.split(","))
        except ValueError as exc:
            raise ValueError(f"episodes.task={self.task!r}: {exc}") from exc


@dataclass
class AdapterConfig:
    """The new LoRA adapter GRPO trains on the LLM (the reference is the model with it disabled)."""

    r: int = 16  # LoRA rank
    alpha: int = 32  # LoRA alpha (scaling alpha / r)
    dropout: float = 0.05  # LoRA dropout
    target_modules: list[str] | None = None  # None: the policy's default target modules
    init_seed: int | None = None  # seed of its random init (None: grpo.seed; the rounds' runs share grpo.seed's)

    def settings(self, default_seed: int) -> dict[str, Any]:
        """-> `policy_bridge.load_for_grpo`'s `lora` dict."""
        out = {"r": self.r, "alpha": self.alpha, "dropout": self.dropout,
               "init_seed": default_seed if self.init_seed is None else self.init_seed}
        if self.target_modules is not None:
            out["target_modules"] = list(self.target_modules)
        return out


@dataclass
class StageConfig:
    """The GRPO stage: an SFT checkpoint in, a GRPO checkpoint (LeRobot `pretrained_model`) out."""

    policy_path: str | None = None  # the SFT checkpoint (a pretrained_model directory; required)
    output_dir: str | None = None  # where the run (or the rounds) write (required)
    mode: str = "offline"  # "offline" (the paper's: the dataset's frames) or "episodes" (whole MuJoCo episodes)
    offline: OfflineConfig = field(default_factory=OfflineConfig)  # the offline mode's settings
    episodes: EpisodesConfig = field(default_factory=EpisodesConfig)  # the episodes mode's settings
    grpo: GRPOConfig = field(default_factory=GRPOConfig)  # the GRPO loop's hyper-parameters
    lora: AdapterConfig = field(default_factory=AdapterConfig)  # the new adapter
    rounds: int = 1  # rounds of runs; round r > 1 starts from round r - 1's weight average
    runs_per_round: list[int] = field(default_factory=lambda: [1])  # runs per round: one value, or one per round
    run_seed_step: int = 4000  # the k-th run of a round has grpo.seed + k * run_seed_step (its own starts)
    round_seed_step: int = 40000  # round r's runs start at grpo.seed + (r - 1) * round_seed_step
    device: str | None = None  # where to train (None: the checkpoint's)
    wandb: bool = False  # also log each step to Weights & Biases (WANDB_MODE: online, offline)
    wandb_project: str = "mobilevla-r1"  # the W&B project (with wandb)

    def __post_init__(self) -> None:
        if self.mode in REMOVED:
            raise ValueError(removed_message(f"mode={self.mode!r}", self.mode))
        if self.mode not in MODES:
            raise ValueError(f"mode={self.mode!r}: expected one of {list(MODES)}")
        if self.grpo.reward_weights is not None or self.grpo.reward_switches is not None:
            raise ValueError(f"grpo.reward_weights / grpo.reward_switches: set {self.mode}.reward_weights and "
                             f"{self.mode}.rewards instead")
        if self.grpo.log_path is not None:
            raise ValueError(f"grpo.log_path={self.grpo.log_path!r}: the stage writes output_dir/grpo_log.jsonl itself")
        if self.rounds < 1:
            raise ValueError(f"rounds={self.rounds}: expected an integer >= 1")
        if len(self.runs_per_round) not in (1, self.rounds) or any(n < 1 for n in self.runs_per_round):
            raise ValueError(f"runs_per_round={self.runs_per_round}: expected one count >= 1, or one per round "
                             f"({self.rounds})")

    @property
    def reward_names(self) -> tuple[str, ...]:
        """Every reward function the mode computes, in log order."""
        return OFFLINE_REWARDS if self.mode == "offline" else EPISODE_REWARDS

    @property
    def mode_settings(self) -> OfflineConfig | EpisodesConfig:
        return self.offline if self.mode == "offline" else self.episodes

    def loop_config(self) -> GRPOConfig:
        """`grpo` with the mode's reward weights and switches, one per `reward_names` entry."""
        mode = self.mode_settings
        return dataclasses.replace(self.grpo, reward_weights=[float(mode.reward_weights.get(n, 1.0)) for n in self.reward_names],
                                   reward_switches=[n in mode.rewards for n in self.reward_names])

    def runs_in_round(self, round_index: int) -> int:
        """How many runs round `round_index` (1-based) holds."""
        return self.runs_per_round[0] if len(self.runs_per_round) == 1 else self.runs_per_round[round_index - 1]

    @property
    def single_run(self) -> bool:
        """One round of one run: the run writes into `output_dir` itself, no average."""
        return self.rounds == 1 and self.runs_in_round(1) == 1


# --------------------------------------------------------------------------------------------- reading it
def _field_types(cls: type) -> dict[str, Any]:
    """The dataclass fields of `cls` that are dataclasses themselves, by name -> their class (else None)."""
    import typing

    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] if dataclasses.is_dataclass(hints[f.name]) else None for f in dataclasses.fields(cls)}


def check_keys(raw: dict, cls: type = StageConfig, where: str = "") -> None:
    """ValueError naming the first key of `raw` (a JSON section) that `cls` has no field for: a removed option with
    the tag that keeps it, a key of the old flat `--config-json` layout with its new place, else the fields."""
    if not isinstance(raw, dict):
        raise ValueError(f"{where or 'config'}: expected a JSON object, got {type(raw).__name__}")
    fields = _field_types(cls)
    grpo_fields = {f.name for f in dataclasses.fields(GRPOConfig)}
    for key, value in raw.items():
        path = f"{where}{key}"
        if key not in fields:
            if path in REMOVED or key in REMOVED:
                raise ValueError(removed_message(path, path if path in REMOVED else key))
            if not where and key in grpo_fields:
                raise ValueError(f"{path}: a GRPO hyper-parameter now lives under 'grpo' (grpo.{key})")
            if not where and key in ("rewards", "reward_weights"):
                raise ValueError(f"{path}: the rewards now live under the mode's section ('offline.{key}' or 'episodes.{key}')")
            raise ValueError(f"{path}: unknown field of {cls.__name__}; expected one of {sorted(fields)}")
        if fields[key] is not None:
            check_keys(value, fields[key], f"{path}.")


def load_stage_config(raw: dict, **overrides: Any) -> StageConfig:
    """A preset's "grpo" section (a dict, the JSON form of `StageConfig`) -> `StageConfig`; `overrides`: top-level
    fields set on top (e.g. the paths train.py knows). ValueError naming the key or field on bad input."""
    import draccus

    check_keys(raw)
    try:
        return draccus.decode(StageConfig, {**raw, **{k: v for k, v in overrides.items() if v is not None}})
    except (draccus.utils.DecodingError, draccus.utils.ParsingError) as exc:
        raise ValueError(config_error(exc)) from exc


def config_error(exc: BaseException) -> str:
    """The message of what draccus refused: our own check's (a field's `__post_init__`, which draccus wraps in
    "Couldn't instantiate class ...") where there is one, else draccus's."""
    import draccus

    errors = draccus.utils
    while isinstance(exc, errors.ParsingError):
        if isinstance(exc, errors.DecodingError) and not isinstance(exc.__cause__, errors.ParsingError) \
                and "Couldn't instantiate" not in exc.message:  # e.g. `grpo.temperature`: Couldn't parse 'hot' into a float
            return f"`{'.'.join(map(str, exc.key_path))}`: {exc.message}"
        if exc.__cause__ is None:
            break
        exc = exc.__cause__
    return str(exc)


def load_stage_file(path: str | Path) -> dict:
    """The JSON file at `path` -> its dict, its keys checked (`check_keys`); ValueError naming the file."""
    path = Path(path)
    try:
        raw = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: not a readable JSON file ({exc})") from exc
    try:
        check_keys(raw)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from exc
    return raw


def check_arguments(argv: list[str]) -> None:
    """Refuse a removed option named on the command line (`--grpo.num_iterations=3`, `--mode=visited`), with the tag;
    other unknown arguments draccus refuses itself."""
    for arg in argv:
        if not arg.startswith("--"):
            continue
        name, _, value = arg[2:].partition("=")
        if name in REMOVED:
            raise ValueError(removed_message(f"--{name}", name))
        if name == "mode" and value in REMOVED:
            raise ValueError(removed_message(f"--mode={value}", value))
