"""`MobileVLAR1Policy`: the LeRobot face of the MobileVLA-R1 network.

Training (`forward`): next-token cross-entropy on the assistant's `<think>...</think><answer>...</answer>`
only (prompt tokens masked). Inference (`select_action`): build the prompt, generate (greedy, KV cache),
parse with the CoT contract, return `(B, 4)` `[vx, vy, wz, action_id]`; a decision is held for
`n_action_steps` control steps or the duration a NaVILA primitive carries. The last reasoning texts are
kept in `last_reasoning` for logging. With `num_frames > 1` the past RGB frames come from the dataset in
training and from `FrameHistory` in `select_action`.
"""

from __future__ import annotations

import builtins
import os
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F  # noqa: N812 (the torch convention)
from lerobot.configs import PreTrainedConfig
from lerobot.policies.pretrained import PreTrainedPolicy
from torch import Tensor

from lerobot_mobilevla import cot
from lerobot_mobilevla.data.cot_targets import CoTTargets
from lerobot_mobilevla.data.episode_frames import EpisodeFrames
from lerobot_mobilevla.data.frame_column import FrameColumn
from lerobot_mobilevla.distributed import data_parallel_denominator, world_size
from lerobot_mobilevla.keys import ACTION
from lerobot_mobilevla.model.config import MobileVLAModelConfig
from lerobot_mobilevla.model.lora import apply_lora
from lerobot_mobilevla.model.tokenizer import decode_completions, encode_prompts, encode_texts, fit_target_ids
from lerobot_mobilevla.model.vla import MobileVLAModel

from . import prompt_recipes
from .configuration_mobilevla_r1 import MobileVLAR1Config
from .decision_log import DecisionLog
from .frame_history import FrameHistory

IGNORE_INDEX = -100
TOKENIZER_FILE = "tokenizer.json"
GOAL_DISTANCE_SCALE_M = 5.0  # goal distances are regressed in units of 5 m (QUARD goals lie 2.5-6 m away)


def frame_weighted_ce(logits: Tensor, labels: Tensor, frame_weights: Tensor) -> Tensor:
    """Next-token CE over the labelled positions, each frame's tokens weighted by its frame weight.

    `logits (B, L, V)` at t predict `labels (B, L)` at t + 1 (transformers' shift; -100 = not in the loss);
    `frame_weights (B,)`. Returns sum_i w_i sum_t ce_it / sum_i w_i n_i, transformers' token mean when all w_i = 1.
    Under DDP (a loss that carries gradients, several processes) the denominator is the global batch's
    (`distributed.data_parallel_denominator`): the update equals one process's on the whole global batch.
    """
    shifted_logits, shifted_labels = logits[:, :-1].float(), labels[:, 1:]
    token_ce = F.cross_entropy(shifted_logits.transpose(1, 2), shifted_labels, ignore_index=IGNORE_INDEX, reduction="none")
    token_weights = frame_weights[:, None].float() * (shifted_labels != IGNORE_INDEX).float()
    denominator = token_weights.sum()
    if token_ce.requires_grad and world_size() > 1:
        denominator = data_parallel_denominator(denominator)
    return (token_ce * token_weights).sum() / denominator.clamp_min(1e-12)


def goal_regression_target(goal: Tensor) -> Tensor:
    """`(B, 2)` [distance m, bearing rad] -> `(B, 3)` [distance / 5 m, sin bearing, cos bearing] (no wrap jump)."""
    distance, bearing = goal[:, 0], goal[:, 1]
    return torch.stack([distance / GOAL_DISTANCE_SCALE_M, torch.sin(bearing), torch.cos(bearing)], dim=1)


def _intrinsics_from_meta(dataset_meta: Any, depth_key: str | None) -> tuple[dict | None, list[float] | None]:
    """Camera intrinsics / pose stored in the dataset's depth feature info (`camera.fx`, `camera.x`, ...)."""
    if dataset_meta is None or depth_key is None:
        return None, None
    info = (dataset_meta.features.get(depth_key) or {}).get("info") or {}
    intrinsics = None
    if all(f"camera.{k}" in info for k in ("fx", "fy", "cx", "cy")):
        shape = dataset_meta.features[depth_key]["shape"]
        intrinsics = {k: float(info[f"camera.{k}"]) for k in ("fx", "fy", "cx", "cy")}
        intrinsics.update(height=float(shape[0]), width=float(shape[1]))
    pose = [float(info[f"camera.{k}"]) for k in ("x", "y", "z")] if all(f"camera.{k}" in info for k in "xyz") else None
    return intrinsics, pose


class MobileVLAR1Policy(PreTrainedPolicy):
    config_class = MobileVLAR1Config
    name = "mobilevla_r1"

    def __init__(self, config: MobileVLAR1Config, dataset_stats: dict | None = None, dataset_meta: Any = None, **kwargs: Any):
        super().__init__(config)
        config.validate_features()
        intrinsics, pose = _intrinsics_from_meta(dataset_meta, config.resolved_depth_key)
        if intrinsics is not None:
            config.camera_intrinsics = intrinsics
        if pose is not None:
            config.camera_in_robot_m = pose
        model_config = MobileVLAModelConfig.from_dict(
            {**config.model, "freeze_vision_tower": config.freeze_vision_tower, "freeze_depth_tower": config.freeze_depth_tower}
        )
        # The pretrained base loads from navila_path / depth_model_path when training starts, and again when a
        # "trainable"-weights checkpoint reloads (its file holds only what training changed).
        from_base = config.init_from_pretrained_components and (
            config.pretrained_path is None or config.checkpoint_weights == "trainable")
        self.load_report = None
        if from_base:
            self.model, self.load_report = MobileVLAModel.from_navila(
                model_config, config.navila_path, config.depth_model_path, dtype=config.torch_dtype,
                allow_partial=config.allow_partial_init, llm_gguf=config.llm_gguf)
        else:
            self.model = MobileVLAModel(model_config)
            for part in (self.model.llm, self.model.vision_tower, self.model.depth_tower):  # the base's precision
                part.to(config.torch_dtype)
        self.tokenizer = self._load_tokenizer(config.tokenizer_name_or_path, self.model.config if from_base else None)
        self.model.adopt_tokenizer(self.tokenizer)  # placeholders and tags as real ids; a no-op for the tiny one
        config.model = self.model.config.to_dict()
        if config.gradient_checkpointing:
            self.model.llm.gradient_checkpointing_enable(gradient_checkpointing_kwargs={"use_reentrant": False})
        if config.use_lora:
            apply_lora(self.model, {"enabled": True, "r": config.lora_r, "alpha": config.lora_alpha,
                                    "dropout": config.lora_dropout, "target_modules": tuple(config.lora_target_modules)})
        self.think_close_id = self.tokenizer.convert_tokens_to_ids(cot.THINK_CLOSE)
        # Auxiliary goal head: the LLM's state (layer goal_head_layer) at the last prompt token (B, D) ->
        # goal_regression_target (B, 3); training only.
        width = self.model.llm.config.hidden_size
        self.goal_head = (
            torch.nn.Sequential(torch.nn.Linear(width, width), torch.nn.GELU(), torch.nn.Linear(width, 3))
            if config.goal_loss_weight > 0 else None
        )
        self.use_depth = config.resolved_depth_key is not None
        self.use_points = config.has_points_input or self.use_depth
        # The towers of a modality this policy never feeds get no gradient: kept out of the optimiser and of
        # DDP's gradient reduction (which otherwise waits for them or needs find_unused_parameters).
        unused = [] if self.use_depth else [self.model.depth_tower, self.model.depth_projector]
        unused += [] if self.use_points else [self.model.point_encoder, self.model.point_projector]
        for module in unused:
            module.requires_grad_(False)
        # CoT targets of the training dataset, looked up by frame index (None outside training).
        self.cot_targets = CoTTargets.from_dataset_meta(dataset_meta, config.recipe) if dataset_meta is not None else None
        # The goal loss's targets, by frame index (the processor drops non-observation columns).
        self.goal_targets = FrameColumn.from_dataset_meta(dataset_meta, config.goal_key) if self.goal_head is not None else None
        if self.goal_head is not None and dataset_meta is not None and self.goal_targets is None:
            raise ValueError(
                f"--policy.goal_loss_weight={config.goal_loss_weight} needs the training dataset's '{config.goal_key}' "
                f"column ([goal distance m, bearing rad], written by lerobot_mobilevla.envs.generate_dataset); "
                f"{getattr(dataset_meta, 'root', 'the dataset')} has none: set --policy.goal_loss_weight=0"
            )
        # The navila recipe's episode-wide history of training frames, read from the dataset by index.
        self.episode_frames = None
        if dataset_meta is not None:
            self.read_history_from(dataset_meta)
        self.last_reasoning: list[str] = []
        self.last_decisions: list[cot.ParsedCommand] = []
        self.last_attempts: list[int] = []  # generations each of the last decisions took (1 + its answer retries)
        self._generator: torch.Generator | None = None  # the sampling_seed stream, made on first use
        self.decision_log = DecisionLog(config.reasoning_log)  # each decision's reasoning, logged while deploying
        self.reset()

    # ------------------------------------------------------------------------------------ save / load
    @staticmethod
    def _load_tokenizer(name_or_path: str | None, base: MobileVLAModelConfig | None = None):
        """The checkpoint's own tokenizer (`name_or_path`), else the pretrained base's (`navila.base_tokenizer`
        of the network `base` loaded: NaVILA's `llm/` one or the GGUF file's), else the shipped tiny one."""
        from transformers import AutoTokenizer

        from lerobot_mobilevla.model.navila import base_tokenizer
        from lerobot_mobilevla.model.tokenizer import load_tiny_tokenizer

        if name_or_path is not None:
            return AutoTokenizer.from_pretrained(name_or_path, trust_remote_code=False)
        if base is not None:
            return base_tokenizer(base)
        return load_tiny_tokenizer()

    def trainable_state_dict(self) -> dict[str, Tensor]:
        """What a "trainable" checkpoint saves: every entry but the frozen pretrained base (LLM, SigLIP, Depth
        Anything): the LoRA adapter, the new vocabulary rows, the projectors, our towers, the goal head."""
        trained = {name for name, p in self.named_parameters() if p.requires_grad}
        base = ("model.llm.", "model.vision_tower.", "model.depth_tower.")
        return {k: v for k, v in self.state_dict().items() if not k.startswith(base) or k in trained}

    def _save_pretrained(self, save_directory: Path, state_dict: dict[str, Tensor] | None = None) -> None:
        if state_dict is None and self.config.checkpoint_weights == "trainable":
            state_dict = {k: v.detach().contiguous() for k, v in self.trainable_state_dict().items()}
        super()._save_pretrained(save_directory, state_dict=state_dict)
        # The tokenizer travels with the weights; its chat template inside tokenizer_config.json because
        # LeRobot's push uploads only *.safetensors, *.json, *.yaml and *.md.
        self.tokenizer.save_pretrained(str(save_directory), save_jinja_files=False)
        if self.load_report is not None:
            self.load_report.save(save_directory)

    @classmethod
    def _load_as_safetensor(cls, model, model_file: str, map_location: str, strict: bool):
        """LeRobot's loading; a "trainable" checkpoint must hold every non-base entry and nothing else."""
        if model.config.checkpoint_weights != "trainable":
            return super()._load_as_safetensor(model, model_file, map_location, strict)
        from safetensors.torch import load_file

        saved = load_file(model_file, device="cpu")
        expected = set(model.trainable_state_dict())
        missing, unexpected = sorted(expected - set(saved)), sorted(set(saved) - expected)
        if missing or unexpected:
            raise ValueError(f"{model_file}: a 'trainable' checkpoint of this network lacks {missing[:10]} and has "
                             f"unknown {unexpected[:10]} (was it saved from another base or LoRA setting?)")
        model.load_state_dict(saved, strict=False)
        return model

    @classmethod
    def from_pretrained(cls: builtins.type[MobileVLAR1Policy], pretrained_name_or_path: str | Path, *, config: PreTrainedConfig | None = None, **kwargs: Any) -> MobileVLAR1Policy:
        """LeRobot's loading, with the checkpoint's own tokenizer (local directory or Hub repo)."""
        hub_kwargs = {k: kwargs[k] for k in ("force_download", "token", "cache_dir", "local_files_only", "revision") if k in kwargs}
        if config is None:
            config = PreTrainedConfig.from_pretrained(pretrained_name_or_path, **hub_kwargs)
        source = str(pretrained_name_or_path)
        if not os.path.isdir(source) or os.path.isfile(os.path.join(source, TOKENIZER_FILE)):
            config.tokenizer_name_or_path = source
        return super().from_pretrained(pretrained_name_or_path, config=config, **kwargs)

    # --------------------------------------------------------------------------------------- LeRobot
    def wrap_with_peft(self, peft_config: Any = None, peft_cli_overrides: dict | None = None) -> PreTrainedPolicy:
        """LeRobot's `--peft.*` (lerobot-train wraps the whole policy in a PeftModel) is refused: this policy's LoRA
        has one home, `--policy.use_lora=true` (`--policy.lora_r`, `lora_alpha`, `lora_dropout`,
        `lora_target_modules`), because its adapter sits on the LLM alone with the vocabulary rows the tokenizer
        added, its checkpoints save and reload it, and GRPO's reference is that adapter switched off."""
        asked = {k: v for k, v in (peft_cli_overrides or {}).items() if v is not None}
        raise ValueError(
            f"mobilevla_r1 takes LoRA through --policy.use_lora=true --policy.lora_r=... --policy.lora_alpha=... "
            f"--policy.lora_dropout=... --policy.lora_target_modules=[...] (defaults r={self.config.lora_r}, "
            f"alpha={self.config.lora_alpha}, on {list(self.config.lora_target_modules)}), not LeRobot's --peft.* "
            f"(given: {asked or peft_config}); drop the --peft flags"
        )

    def get_optim_params(self) -> list[torch.nn.Parameter]:
        return [p for p in self.parameters() if p.requires_grad]

    def reset(self) -> None:
        """Forget held commands and past frames (call at every episode start)."""
        self._held: Tensor | None = None
        self._remaining: Tensor | None = None
        sampling = "episode" if self.config.prompt_recipe == "navila" else "stride"
        self._history = FrameHistory(self.config.num_frames, self.config.frame_stride, sampling)
        self.decision_log.reset()

    # ---------------------------------------------------------------------------------------- inputs
    def _tasks(self, batch: dict[str, Any], batch_size: int) -> list[str]:
        tasks = batch.get("task")
        if isinstance(tasks, str):
            tasks = [tasks] * batch_size
        if tasks is None or len(tasks) != batch_size:
            raise ValueError(f"batch['task']: expected {batch_size} instruction strings, got {tasks!r}")
        for i, task in enumerate(tasks):
            if not isinstance(task, str) or not task.strip():
                raise ValueError(f"batch['task'][{i}]: expected a non-empty instruction string, got {task!r}")
        return list(tasks)

    def _visual(self, batch: dict[str, Any], key: str, channels: int, size: int, frames: int | None) -> Tensor:
        """(B, C, H, W) or (B, T, C, H, W) -> resized (B, T, C, size, size) (frames) or (B, C, size, size)."""
        if key not in batch:
            raise KeyError(
                f"the observation has no '{key}', a camera this checkpoint needs; it expects the input features "
                f"{ {k: tuple(f.shape) for k, f in (self.config.input_features or {}).items()} } and got "
                f"{sorted(k for k in batch if k.startswith('observation'))} (give the robot that camera, map one "
                "with --rename_map, or use a checkpoint trained without it)"
            )
        x = batch[key]
        if not isinstance(x, Tensor) or x.dim() not in (4, 5) or x.shape[-3] != channels:
            shape = tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__
            raise ValueError(f"'{key}': expected (B, {channels}, H, W) or (B, T, {channels}, H, W), got {shape}")
        x = x.float()
        if x.dim() == 4:
            x = x.unsqueeze(1)
        b, t = x.shape[:2]
        x = F.interpolate(x.flatten(0, 1), size=(size, size), mode="bilinear", align_corners=False).view(b, t, channels, size, size)
        if frames is None:
            return x[:, -1]
        if t < frames:  # repeat the oldest frame (the episode start)
            x = torch.cat([x[:, :1].expand(b, frames - t, *x.shape[2:]), x], dim=1)
        return x[:, -frames:]

    def model_inputs(self, batch: dict[str, Any]) -> dict[str, Tensor]:
        """The model's tensors from a preprocessed batch: pixel_values (B, T, 3, S, S) in [0, 1], depth_values
        (B, 1, S, S) metres, point_values (B, N, 3) metres (only the modalities this policy uses)."""
        mc = self.model.config
        inputs = {"pixel_values": self._visual(batch, self.config.resolved_rgb_key, 3, mc.image_size, self.config.num_frames)}
        if self.use_depth:
            inputs["depth_values"] = self._visual(batch, self.config.resolved_depth_key, 1, mc.depth_size, None)
        if self.use_points:
            points = batch.get(self.config.points_key)
            if isinstance(points, Tensor) and points.dim() == 2:  # one unbatched (N, 3) cloud
                points = points.unsqueeze(0)
            if isinstance(points, Tensor) and points.dim() == 4:  # (B, T, N, 3) with past frames: the current one
                points = points[:, -1]
            if not isinstance(points, Tensor) or points.dim() != 3 or points.shape[-1] != 3:
                raise ValueError(f"'{self.config.points_key}': expected (B, N, 3) metres, got {None if points is None else tuple(points.shape)}")
            points = torch.nan_to_num(points.float(), nan=0.0, posinf=0.0, neginf=0.0)
            if points.shape[1] != mc.num_points:  # evenly spaced subset / repetition to the model's N
                idx = torch.linspace(0, points.shape[1] - 1, mc.num_points, device=points.device).round().long()
                points = points[:, idx]
            inputs["point_values"] = points
        return inputs

    def prompt_text(self, task: str) -> str:
        """The chat-formatted prompt of the config's `prompt_recipe` (`prompt_recipes.prompt_text`)."""
        counts = self.model.config.placeholder_counts(self.config.num_frames)
        return prompt_recipes.prompt_text(self.config.prompt_recipe, self.tokenizer, task, counts, self.config.num_frames,
                                          self.use_depth, self.use_points, self.config.actions)

    def prompt_inputs(self, tasks: list[str], device: torch.device | str | None = None) -> tuple[Tensor, Tensor]:
        """The prompts of `tasks` as model inputs: `(input_ids, attention_mask)` (B, P), left-padded
        (`tokenizer.encode_prompts`); what training, `generate_completions` and GRPO feed the model."""
        return encode_prompts(self.tokenizer, [self.prompt_text(t) for t in tasks], device)

    def targets_for(self, batch: dict[str, Any], tasks: list[str]) -> list[str]:
        """CoT target per sample: the recipe-rendered language rows, else the canonical answer of `action`."""
        actions = batch.get(ACTION)
        if not isinstance(actions, Tensor) or actions.dim() != 2 or actions.shape[1] != 4:
            raise ValueError(f"batch['action']: expected (B, 4) [vx, vy, wz, action_id], got {None if actions is None else tuple(actions.shape)}")
        indices = batch.get("index")
        targets = []
        for i, task in enumerate(tasks):
            text = None
            if self.cot_targets is not None and indices is not None:
                text = self.cot_targets.target_for(int(indices[i]), task)
            if text is None:
                text = cot.completion_for_action_vector(actions[i].tolist(), actions=self.config.actions)
            targets.append(text)
        return targets

    # -------------------------------------------------------------------------------------- training
    def forward(self, batch: dict[str, Any]) -> tuple[Tensor, dict[str, float]]:
        """Masked next-token CE on the target completion (its stop frames weighted `stop_loss_weight` times; + the
        weighted goal loss when on); a CoT longer than `max_target_tokens` is cut inside its reasoning, keeping the
        answer (`fit_target_ids`). -> (loss, logs)."""
        batch = self.with_episode_history(batch)
        inputs = self.model_inputs(batch)
        b = inputs["pixel_values"].shape[0]
        tasks = self._tasks(batch, b)
        device = inputs["pixel_values"].device
        prompt_ids, prompt_mask = self.prompt_inputs(tasks)
        target_texts = self.targets_for(batch, tasks)
        budget = self.config.max_target_tokens - 1
        targets = [fit_target_ids(t, budget, self.think_close_id) + [self.tokenizer.eos_token_id]
                   for t in encode_texts(self.tokenizer, target_texts)]
        # Prompts left-padded to end at one column P, targets right-padded after it: the LM head then runs on
        # the target positions only (`logits_to_keep`), not on the ~2K prompt tokens of the paper preset.
        prompt_len, target_len = prompt_ids.shape[1], max(len(t) for t in targets)
        target_ids = torch.full((b, target_len), self.tokenizer.pad_token_id, dtype=torch.long)
        target_mask = torch.zeros((b, target_len), dtype=torch.long)
        labels = torch.full((b, target_len + 1), IGNORE_INDEX, dtype=torch.long)  # positions P-1 .. L-1
        for i, t in enumerate(targets):  # the prompt is masked out of the loss
            target_ids[i, : len(t)] = torch.tensor(t)
            target_mask[i, : len(t)] = 1
            labels[i, 1 : 1 + len(t)] = torch.tensor(t)
        ids, mask = torch.cat([prompt_ids, target_ids], dim=1), torch.cat([prompt_mask, target_mask], dim=1)
        out = self.model(input_ids=ids.to(device), attention_mask=mask.to(device), logits_to_keep=target_len + 1,
                         output_hidden_states=self.goal_head is not None, **inputs)
        is_stop = torch.tensor([self._is_stop(t) for t in target_texts], dtype=torch.bool)
        frame_weights = torch.where(is_stop, self.config.stop_loss_weight, 1.0).to(device)
        loss = frame_weighted_ce(out.logits, labels.to(device), frame_weights)
        logs = {"ce_loss": float(loss.detach()), "target_tokens": float((labels != IGNORE_INDEX).sum()) / b,
                "stop_frames": float(is_stop.float().mean())}
        if self.goal_head is not None:
            state = out.hidden_states[self.config.goal_head_layer]
            goal_loss = self.goal_loss(state[:, prompt_len - 1], batch)  # every prompt ends at column P - 1
            loss = loss + self.config.goal_loss_weight * goal_loss
            logs["goal_loss"] = float(goal_loss.detach())
        logs["loss"] = float(loss.detach())
        return loss, logs

    def read_history_from(self, dataset_meta: Any) -> None:
        """Read the navila recipe's past frames of dataset samples from this dataset (`EpisodeFrames`); a no-op
        for the mobilevla recipe (LeRobot's delta timestamps give its frames) and for a single frame."""
        if self.config.prompt_recipe == "navila" and self.config.num_frames > 1:
            self.episode_frames = EpisodeFrames(dataset_meta, self.config.resolved_rgb_key)

    def with_episode_history(self, batch: dict[str, Any]) -> dict[str, Any]:
        """The navila recipe on dataset samples: the RGB frames of each sample's episode so far (`EpisodeFrames`),
        read by its `index`, in place of the single current frame LeRobot gives. Unchanged without a dataset to
        read from (`read_history_from`) or without `index` (observations from an env keep their own history)."""
        key = self.config.resolved_rgb_key
        if (self.episode_frames is None or not isinstance(batch.get(key), Tensor) or batch[key].dim() != 4
                or not isinstance(batch.get("index"), Tensor)):
            return batch
        frames = self.episode_frames.history(batch["index"], batch[key], self.config.num_frames)
        return {**batch, key: frames}

    def _is_stop(self, target_text: str) -> bool:
        """Whether a training target's answer is the `stop` action (read by the CoT contract's parser)."""
        parsed = cot.parse_completion(target_text, self.config.actions)
        return parsed.ok and parsed.action == "stop"

    def goal_loss(self, prompt_state: Tensor, batch: dict[str, Any]) -> Tensor:
        """MSE between the goal head on `prompt_state (B, D)` and the frames' goal (B, 2) [m, rad]: `batch[goal_key]`
        when given, else the training dataset's column looked up by `batch["index"]`."""
        goal = batch.get(self.config.goal_key)
        if goal is None and self.goal_targets is not None and isinstance(batch.get("index"), Tensor):
            goal = self.goal_targets.lookup(batch["index"])
        if not isinstance(goal, Tensor) or goal.dim() != 2 or goal.shape[1] != 2:
            got = tuple(goal.shape) if isinstance(goal, Tensor) else ("missing" if goal is None else type(goal).__name__)
            raise ValueError(
                f"--policy.goal_loss_weight={self.config.goal_loss_weight} needs batch['{self.config.goal_key}'] as (B, 2) "
                f"[goal distance m, bearing rad] or a training dataset with that column (our MuJoCo generator writes it), got {got}; set --policy.goal_loss_weight=0 "
                "for datasets without it"
            )
        assert self.goal_head is not None
        predicted = self.goal_head(prompt_state.float())
        return F.mse_loss(predicted, goal_regression_target(goal.float().to(predicted.device)))

    # ------------------------------------------------------------------------------------- inference
    @torch.no_grad()
    def generate_completions(self, batch: dict[str, Any], **overrides: Any) -> list[str]:
        """Generate one completion text per sample (decoding settings from the config, or `overrides`)."""
        inputs = self.model_inputs(batch)
        tasks = self._tasks(batch, inputs["pixel_values"].shape[0])
        ids, mask = self.prompt_inputs(tasks, inputs["pixel_values"].device)
        settings = {"max_new_tokens": self.config.max_new_tokens, "do_sample": self.config.do_sample,
                    "temperature": self.config.temperature, "top_p": self.config.top_p, "use_cache": self.config.use_cache}
        settings.update(overrides)
        if settings["do_sample"] and self.config.sampling_seed is not None:
            settings.setdefault("generator", self._sampling_generator(ids.device))
        out = self.model.generate(input_ids=ids, attention_mask=mask, eos_token_id=self.tokenizer.eos_token_id,
                                  pad_token_id=self.tokenizer.pad_token_id, **inputs, **settings)
        return self.decode(out[:, ids.shape[1]:])

    def _sampling_generator(self, device: torch.device) -> torch.Generator:
        """The policy's own random stream (`sampling_seed`), made on first use on `device` and kept for the
        policy's life (across episodes, as the global stream is)."""
        if self._generator is None or self._generator.device != device:
            self._generator = torch.Generator(device=device).manual_seed(int(self.config.sampling_seed))
        return self._generator

    def decode(self, completion_ids: Tensor) -> list[str]:
        """Token ids -> text by the rule GRPO uses too (`tokenizer.decode_completions`: specials dropped, CoT tags kept)."""
        return decode_completions(self.tokenizer, completion_ids)

    def _decide(self, batch: dict[str, Any], **decoding: Any) -> tuple[Tensor, Tensor]:
        """One decision per sample -> commands (B, 4) [vx m/s, vy m/s, wz rad/s, action id] and how many control
        steps each is held (B,). A sample whose answer does not parse is generated again, up to
        `answer_retries` times; one that never parses gets the CoT contract's safe stop. `decoding` overrides
        the config's generation settings (`generate_completions`)."""
        def parse(text: str) -> cot.ParsedCommand:
            return cot.parse_completion(text, self.config.actions, self.config.limits)

        texts = self.generate_completions(batch, **decoding)
        tasks = self._tasks(batch, len(texts))
        parsed = [parse(t) for t in texts]
        self.last_attempts = [1] * len(texts)
        for _ in range(self.config.answer_retries):
            failed = [i for i, p in enumerate(parsed) if not p.ok]
            if not failed:
                break
            for i, text in zip(failed, self.generate_completions(_batch_rows(batch, failed, len(texts)), **decoding), strict=True):
                texts[i], parsed[i] = text, parse(text)
                self.last_attempts[i] += 1
        self.last_reasoning, self.last_decisions = texts, parsed
        self.decision_log.publish(texts, parsed, tasks)
        commands = torch.stack([torch.from_numpy(p.as_vector()) for p in parsed])
        holds = torch.tensor(
            [max(1, round(p.duration_s * self.config.control_fps)) if p.duration_s else self.config.n_action_steps for p in parsed]
        )
        return commands, holds

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Any], decoding: dict[str, Any] | None = None, **kwargs: Any) -> Tensor:
        """One fresh decision per sample, held: -> (B, T, 4), the command repeated for the T control steps it is
        held (`n_action_steps`, or a primitive's duration; the batch's shortest), what LeRobot's async server sends
        as one chunk. `decoding` overrides the config's generation settings (e.g. `{"do_sample": True}`)."""
        self.eval()
        commands, holds = self._decide(batch, **(decoding or {}))
        steps = int(holds.min())
        return commands.unsqueeze(1).expand(-1, steps, -1).contiguous().to(batch[self.config.resolved_rgb_key].device)

    @torch.no_grad()
    def select_action(self, batch: dict[str, Any], **kwargs: Any) -> Tensor:
        """The command to run now -> (B, 4); a new decision only where the held one has run out. With
        `num_frames > 1`, each call's RGB frame (B, 3, H, W) joins the episode's history, which is what the
        model reads."""
        self.eval()
        rgb_key = self.config.resolved_rgb_key
        device = batch[rgb_key].device
        b = batch[rgb_key].shape[0]
        keeps_history = self.config.num_frames > 1 and batch[rgb_key].dim() == 4
        if keeps_history:
            self._history.push(batch[rgb_key])
        self.decision_log.tick()
        if self._held is None or self._held.shape[0] != b:
            self._held = torch.zeros(b, 4)
            self._remaining = torch.zeros(b, dtype=torch.long)
        due = self._remaining <= 0
        if due.any():
            if keeps_history:
                batch = {**batch, rgb_key: self._history.stacked()}
            commands, holds = self._decide(batch)
            self._held[due] = commands[due]
            self._remaining[due] = holds[due]
        self._remaining -= 1
        return self._held.clone().to(device)


def _batch_rows(batch: dict[str, Any], rows: list[int], batch_size: int) -> dict[str, Any]:
    """The samples `rows` of a policy batch: every tensor or list with `batch_size` entries is indexed along its
    first dimension; anything else (a task string shared by all, a scalar) is kept as it is."""
    picked: dict[str, Any] = {}
    for key, value in batch.items():
        if isinstance(value, Tensor) and value.dim() > 0 and value.shape[0] == batch_size:
            picked[key] = value[torch.tensor(rows, device=value.device)]
        elif isinstance(value, (list, tuple)) and len(value) == batch_size:
            picked[key] = [value[i] for i in rows]
        else:
            picked[key] = value
    return picked
