"""What the GRPO loop (`grpo.py`) needs from a `MobileVLAR1Policy` checkpoint, and back.

- `load_checkpoint(path, device)`: a `pretrained_model` directory -> (policy, preprocessor, postprocessor),
  offline (also what the scripts and train.py use to look at a checkpoint).
- `merge_adapter(policy)`: a LoRA adapter on the policy's LLM folded into its base weights (`use_lora` off).
- `load_for_grpo(path, lora)`: the SFT checkpoint with a NEW LoRA adapter on its LLM (an adapter it already
  had is merged into the base weights first), only the adapter trainable, so that "adapter disabled" is
  exactly the SFT model (the GRPO reference, no second copy). The policy config records `use_lora` and the
  LoRA fields, so the saved checkpoint rebuilds with the adapter.
- `frames_to_prompt_batch(policy, preprocessor)`: the offline mode's `to_batch`: LeRobotDataset frames ->
  the checkpoint's preprocessor -> `PromptBatch` (model inputs, chat prompts, ground-truth `velocity` and
  `action` columns from the frames' `action` = `[vx, vy, wz, action_id]`, CONTRACTS.md section 2).
- `observation_prompt_batch(policy, preprocessor, batch)`: the same for an already collated batch (the
  episodes mode builds one from env observations).
- `bound_rewards(names, policy)`: the reward functions of `lerobot_mobilevla.rewards` with the policy's
  action vocabulary and velocity limits bound, keeping their names for the logs.
- `save_checkpoint(policy, pre, post, directory)`: LeRobot's `pretrained_model` layout (config, weights,
  tokenizer, both processors), written next to the target and moved into place (never half written).
"""

from __future__ import annotations

import shutil
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch

from lerobot_mobilevla import cot
from lerobot_mobilevla.keys import ACTION
from lerobot_mobilevla.model.config import LoraSettings
from lerobot_mobilevla.model.lora import apply_lora

from .grpo import PromptBatch, RewardFunc, freeze_all_but_adapters

DEFAULT_LORA = {"r": LoraSettings.r, "alpha": LoraSettings.alpha, "dropout": LoraSettings.dropout}  # the paper's (section 4.1)
LORA_KEYS = ("r", "alpha", "dropout", "target_modules", "init_seed")


def load_checkpoint(policy_path: str | Path, device: str | None = None) -> tuple[Any, Any, Any]:
    """A mobilevla_r1 `pretrained_model` directory -> `(policy, preprocessor, postprocessor)`, offline, on
    `device` (default: the checkpoint's). FileNotFoundError naming the missing file when it is no checkpoint."""
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_mobilevla.policy.modeling_mobilevla_r1 import MobileVLAR1Policy

    path = Path(policy_path)
    for name in ("config.json", "model.safetensors"):
        if not (path / name).is_file():
            raise FileNotFoundError(f"{path}: not a pretrained_model directory (no {name})")
    policy = MobileVLAR1Policy.from_pretrained(path)
    if device is not None:
        policy.config.device = device
        policy.to(device)
    preprocessor, postprocessor = make_pre_post_processors(
        policy.config, pretrained_path=str(path), preprocessor_overrides={"device_processor": {"device": str(policy.config.device)}}
    )
    return policy, preprocessor, postprocessor


def load_checkpoint_for_cli(policy_path: str | Path, flag: str = "--policy-path") -> tuple[Any, Any, Any]:
    """`load_checkpoint` for a command line: a path that is no checkpoint refused with a SystemExit naming `flag`;
    the policy in eval mode."""
    try:
        policy, preprocessor, postprocessor = load_checkpoint(policy_path)
    except FileNotFoundError as exc:
        raise SystemExit(f"{flag}: {exc}") from exc
    policy.eval()
    return policy, preprocessor, postprocessor


def merge_adapter(policy: Any) -> None:
    """Fold a LoRA adapter on `policy.model.llm` into its base weights (peft's `merge_and_unload`), in place;
    the config then says `use_lora=False` and `checkpoint_weights="full"` (the base no longer equals the
    pretrained one, so checkpoints hold every weight). A policy without an adapter is left as it is."""
    from peft import PeftModel

    if isinstance(policy.model.llm, PeftModel):
        policy.model.llm = policy.model.llm.merge_and_unload()
        policy.config.use_lora = False
        policy.config.checkpoint_weights = "full"


def load_for_grpo(
    policy_path: str | Path, lora: dict | None = None, device: str | None = None, fresh_adapter: bool = True,
) -> tuple[Any, Any, Any]:
    """-> `(policy, preprocessor, postprocessor)` of the checkpoint at `policy_path`, ready for `train_grpo`.

    lora: `{"r", "alpha", "dropout", "target_modules", "init_seed"}` overrides of the paper's r=16, alpha=32,
    dropout 0.05 (target modules: the policy config's); `init_seed` seeds the new adapter's random init (its
    `lora_A`; `lora_B` starts at zero) without touching the global torch stream (default: unseeded, as torch).
    fresh_adapter=False keeps the checkpoint's adapter as it is (to resume a GRPO run from its own checkpoint).
    The policy is in train mode with only the adapter trainable.
    """
    from peft import PeftModel

    settings = dict(DEFAULT_LORA, **(lora or {}))
    unknown = sorted(set(settings) - set(LORA_KEYS))
    if unknown:
        raise ValueError(f"grpo 'lora' settings: unknown keys {unknown}; expected some of {list(LORA_KEYS)}")
    init_seed = settings.get("init_seed")
    if init_seed is not None and (not isinstance(init_seed, int) or isinstance(init_seed, bool)):
        raise ValueError(f"grpo 'lora' init_seed={init_seed!r}: expected an integer (the new adapter's init seed)")
    policy, preprocessor, postprocessor = load_checkpoint(policy_path, device)
    if not fresh_adapter:
        if not isinstance(policy.model.llm, PeftModel):
            raise ValueError(f"{policy_path}: has no LoRA adapter to resume from (config use_lora={policy.config.use_lora})")
        freeze_all_but_adapters(policy.model)
        policy.train()
        return policy, preprocessor, postprocessor
    merge_adapter(policy)  # an SFT adapter becomes part of the frozen base
    cfg = policy.config
    cfg.use_lora = True
    cfg.lora_r, cfg.lora_alpha, cfg.lora_dropout = int(settings["r"]), int(settings["alpha"]), float(settings["dropout"])
    if "target_modules" in settings:
        cfg.lora_target_modules = list(settings["target_modules"])
    with torch.random.fork_rng(enabled=init_seed is not None):
        if init_seed is not None:
            torch.manual_seed(init_seed)
        apply_lora(policy.model, {"enabled": True, "r": cfg.lora_r, "alpha": cfg.lora_alpha, "dropout": cfg.lora_dropout,
                                  "target_modules": tuple(cfg.lora_target_modules)})
    policy.model.to(policy.config.device)
    freeze_all_but_adapters(policy.model)
    policy.train()
    return policy, preprocessor, postprocessor


def observation_prompt_batch(policy: Any, batch: dict[str, Any], reward_columns: dict[str, list]) -> PromptBatch:
    """A preprocessed batch (`task` list + observation tensors, leading dim B) -> `PromptBatch`.

    Prompts are the policy's own prompt inputs (`policy.prompt_inputs`: chat prompts, left-padded), the ones
    `policy.generate_completions` and SFT feed the model.
    """
    tasks = batch.get("task")
    if isinstance(tasks, str):
        tasks = [tasks]
    inputs = policy.model_inputs(policy.with_episode_history(batch))  # the navila recipe's frames, as in SFT
    n = inputs["pixel_values"].shape[0]
    if not isinstance(tasks, list) or len(tasks) != n or not all(isinstance(t, str) and t.strip() for t in tasks):
        raise ValueError(f"batch['task']: expected {n} non-empty instruction strings, got {tasks!r}")
    prompts = [policy.prompt_text(task) for task in tasks]
    input_ids, attention_mask = policy.prompt_inputs(tasks, inputs["pixel_values"].device)
    inputs = {"input_ids": input_ids, "attention_mask": attention_mask, **inputs}
    for name, values in reward_columns.items():
        if len(values) != n:
            raise ValueError(f"reward column {name!r} has {len(values)} values for {n} prompts")
    return PromptBatch(inputs, prompts, reward_columns)


def frames_to_prompt_batch(policy: Any, preprocessor: Callable) -> Callable[[list[dict]], PromptBatch]:
    """`to_batch(frames)` for `FramePromptSource` over a LeRobotDataset of step-level frames.

    Each frame's `action` (4,) `[vx m/s, vy m/s, wz rad/s, action_id]` gives the ground truth: the
    `velocity` column `[vx, vy, wz]` and the `action` column (its label in the policy's vocabulary).
    """
    from lerobot.utils.collate import lerobot_collate_fn

    actions = tuple(policy.config.actions)

    def to_batch(frames: list[dict]) -> PromptBatch:
        truth = []
        for frame in frames:
            vector = frame.get(ACTION)
            if not isinstance(vector, torch.Tensor) or tuple(vector.shape) != (4,):
                got = tuple(vector.shape) if isinstance(vector, torch.Tensor) else repr(vector)
                raise ValueError(f"dataset frame {frame.get('index')}: 'action' must be (4,) [vx, vy, wz, action_id], got {got}")
            truth.append(cot.safe_command(vector.tolist(), actions, policy.config.limits))
        batch = preprocessor(lerobot_collate_fn(frames))
        columns = {"velocity": [[float(v) for v in t[:3]] for t in truth],
                   "action": [cot.action_label(t[3], actions) for t in truth]}
        return observation_prompt_batch(policy, batch, columns)

    return to_batch


def bind_reward(func: Callable[..., list], **bound: Any) -> RewardFunc:
    """`func` with keyword arguments fixed (e.g. `actions`, `limits`), keeping `func.__name__` for the logs."""

    def reward(prompts, completions, **columns):
        return func(prompts, completions, **{**columns, **bound})

    reward.__name__ = getattr(func, "__name__", "reward")
    reward.__doc__ = func.__doc__
    return reward


def bound_rewards(functions: dict[str, Callable[..., list]], names: Sequence[str], policy: Any) -> list[RewardFunc]:
    """The named reward functions (in `names` order) with the policy's `actions` and `limits` bound."""
    unknown = [name for name in names if name not in functions]
    if unknown:
        raise ValueError(f"grpo rewards: unknown {unknown}; expected names from {sorted(functions)}")
    return [bind_reward(functions[name], actions=tuple(policy.config.actions), limits=policy.config.limits) for name in names]


def save_checkpoint(policy: Any, preprocessor: Any, postprocessor: Any, directory: str | Path) -> Path:
    """Write LeRobot's `pretrained_model` layout at `directory` (replacing what was there). -> directory."""
    directory = Path(directory)
    staging = directory.with_name(directory.name + ".tmp")
    shutil.rmtree(staging, ignore_errors=True)
    policy.save_pretrained(staging)
    preprocessor.save_pretrained(staging)
    postprocessor.save_pretrained(staging)
    old = directory.with_name(directory.name + ".old")
    shutil.rmtree(old, ignore_errors=True)
    if directory.exists():
        directory.rename(old)
    staging.rename(directory)
    shutil.rmtree(old, ignore_errors=True)
    return directory
