"""GRPO, the second training stage of MobileVLA-R1 (paper section "Reinforcement Learning").

The whole algorithm in one file, readable top to bottom (cleanrl / nanoGPT style), with TRL 1.16's names
(`num_generations`, `beta`, `epsilon`, `max_completion_length`, `temperature`, `scale_rewards`,
`loss_type`; one optimiser update per generation batch, TRL's default `num_iterations=1`) and TRL's reward
signature `f(prompts, completions, completion_ids, **columns) -> list[float | None]`. It works for any model with the transformers causal-LM call signature:
`model(input_ids, attention_mask, **extras) -> .logits` and `model.generate(input_ids, attention_mask,
**extras, ...)`, where `extras` are the multimodal tensors (`pixel_values`, `depth_values`, `point_values`,
leading dim = batch) that TRL's `GRPOTrainer` cannot pass through (REFERENCE section 6).

One step, for `samples_per_step` prompts (B) and `num_generations` responses each (N):

1. `generate_groups`: the B prompts repeated N times, sampled as ONE batch with `temperature`.
2. `score_completions`: every reward function on the B*N completions -> (B*N, K); weighted sum -> rewards.
3. `group_advantages`: `advantages = (rewards - group mean) / (group std + 1e-4)` (TRL: unbiased std).
4. `ref_logps` (the frozen reference: with LoRA the same model with the adapter disabled, no second copy;
   otherwise a deep-copied frozen model).
5. One update (TRL's `num_iterations=1`: `old_logps` are the detached `logps`, so `ratio = 1` and the clipped
   objective's gradient is the policy gradient): `min(ratio * A, clip(ratio, 1 - epsilon, 1 + epsilon) * A)`,
   the k3 KL `exp(ref - logps) - (ref - logps) - 1`, `per_token_loss = -(objective - beta * kl)`, reduced by
   `loss_type` over the completion tokens, backward, gradient clipping, one AdamW step.

Loss reduction (`loss_type`, TRL's definitions, single process):
- "dapo" (TRL's default, ours too): sum of `per_token_loss` over every completion token of the generation
  batch divided by the number of those tokens (a token-level mean; every token weighs the same).
- "grpo": the mean over completions of each completion's per-token mean (the original GRPO paper).
Under several processes (`distributed.py`, `accelerate launch`) both reduce over the global batch of every rank.

Modes. Offline (the paper's): a `PromptSource` yields `PromptBatch`es (model inputs + prompt texts + ground
truth columns for the rewards), e.g. `FramePromptSource` over a LeRobotDataset with the policy's
`frames -> PromptBatch` function. Episodes (MuJoCo, `episodes.py`): pass another `generate_fn` to
`train_grpo` that returns `Groups` whose `reward_columns` carry what the episodes measured (success,
progress) per completion; the reward functions then read those columns. Nothing else changes.
"""

from __future__ import annotations

import contextlib
import copy
import inspect
import json
import math
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, NamedTuple, Protocol

import torch
from torch import Tensor, nn
from tqdm.auto import tqdm

from lerobot_mobilevla.model.tokenizer import decode_completions, encode_prompts

from .distributed import SingleProcess

RewardFunc = Callable[..., list]

LOSS_TYPES = ("dapo", "grpo")
SCALE_REWARDS = ("group", "batch", "none")
STD_EPS = 1e-4  # TRL's epsilon in the advantage denominator


@dataclass
class GRPOConfig:
    """Hyper-parameters of the GRPO loop; defaults follow the paper (section "Implementation details": "the model
    generates 8 responses per sample, and 5 samples are used for each optimization step", "1K steps",
    "beta = 0.04, clip_param = 0.2", "AdamW, learning rate 1e-6"). Each field's comment is its `--help` line."""

    num_generations: int = 8  # responses sampled per prompt (a group; >= 2)
    samples_per_step: int = 5  # prompts (offline: frames; episodes: starts) per optimisation step
    max_steps: int = 1000  # optimisation steps of a run
    max_completion_length: int = 256  # new tokens per response
    temperature: float = 1.0  # sampling temperature of the responses (> 0)
    top_p: float = 1.0  # nucleus sampling (1 = off)
    top_k: int = 0  # top-k sampling (0 = off, TRL's default)
    generation_kwargs: dict[str, Any] = field(default_factory=dict)  # extra `generate` kwargs (TRL's name)
    beta: float = 0.04  # weight of the k3 KL to the reference (0 = no reference pass)
    epsilon: float = 0.2  # clip range of the ratio
    loss_type: str = "dapo"  # "dapo": token-level mean over the batch; "grpo": mean of per-completion means
    scale_rewards: str = "group"  # advantage scale: "group" std, "batch" std or "none"
    reward_weights: Sequence[float] | None = None  # one weight per reward function (set by the stage from its mode's reward_weights)
    reward_switches: Sequence[bool] | None = None  # one on/off per reward function (set by the stage from its mode's rewards)
    learning_rate: float = 1e-6  # AdamW learning rate (constant)
    weight_decay: float = 0.0  # AdamW weight decay
    adam_betas: tuple[float, float] = (0.9, 0.999)  # AdamW betas
    max_grad_norm: float = 1.0  # gradient clipping norm (> 0)
    micro_batch_size: int | None = None  # sequences per forward/backward (None: the whole generation batch)
    seed: int = 0  # torch's seed for sampling; the stage's world starts and frame order follow it too
    log_path: str | Path | None = None  # JSONL, one line per step (set by the stage: grpo_log.jsonl)
    log_every: int = 1  # steps between lines printed to stdout (0 = none)
    save_steps: int = 0  # save every this many steps, for resuming (0 = only at the end)
    progress: bool = True  # show a tqdm bar

    def __post_init__(self) -> None:
        if self.loss_type not in LOSS_TYPES:
            raise ValueError(f"GRPOConfig.loss_type={self.loss_type!r}: expected one of {LOSS_TYPES}")
        if self.scale_rewards not in SCALE_REWARDS:
            raise ValueError(f"GRPOConfig.scale_rewards={self.scale_rewards!r}: expected one of {SCALE_REWARDS}")
        for name in ("num_generations", "samples_per_step", "max_completion_length"):
            if getattr(self, name) < 1:
                raise ValueError(f"GRPOConfig.{name}={getattr(self, name)!r}: expected an integer >= 1")
        if self.num_generations < 2:
            raise ValueError(
                f"GRPOConfig.num_generations={self.num_generations}: a group needs at least 2 responses "
                "for a group-relative advantage"
            )
        if self.temperature <= 0:
            raise ValueError(f"GRPOConfig.temperature={self.temperature!r}: expected > 0 (sampling)")
        if not 0 <= self.epsilon < 1:
            raise ValueError(f"GRPOConfig.epsilon={self.epsilon!r}: expected 0 <= epsilon < 1")
        if not self.max_grad_norm > 0:
            raise ValueError(f"GRPOConfig.max_grad_norm={self.max_grad_norm!r}: expected > 0 (gradient clipping)")


# ----------------------------------------------------------------------------------------------------------
# Data: what the loop reads (offline mode)
# ----------------------------------------------------------------------------------------------------------


class PromptBatch(NamedTuple):
    """B prompts as model inputs, their texts, and the ground truth the rewards read.

    model_inputs: `input_ids` (B, P) long, LEFT-padded; `attention_mask` (B, P); any extra tensors with a
        leading batch dim B (`pixel_values` (B, T, 3, H, W), `depth_values` (B, 1, H, W) metres,
        `point_values` (B, N, 3) metres) passed to `model(...)` and `model.generate(...)` as they are.
    prompts: B prompt texts (for the reward functions' `prompts` argument).
    reward_columns: column name -> list of B values (e.g. `velocity` [vx, vy, wz], `action` label).
    """

    model_inputs: dict[str, Tensor]
    prompts: list[str]
    reward_columns: dict[str, list]


class PromptSource(Protocol):
    """An endless iterable of `PromptBatch`es of `samples_per_step` prompts each."""

    def __iter__(self) -> Iterator[PromptBatch]: ...


class FramePromptSource:
    """Endless shuffled batches from a map-style dataset (a LeRobotDataset, a list of dicts, ...).

    `to_batch(items) -> PromptBatch` turns `samples_per_step` items into model inputs (for LeRobot frames:
    the policy's preprocessing; for text rows: `text_prompt_batcher`). `indices` restricts sampling to a
    subset (e.g. the frames that carry a step-level CoT row). Each epoch is a fresh permutation from `seed`.
    """

    def __init__(
        self,
        dataset: Any,
        to_batch: Callable[[list], PromptBatch],
        samples_per_step: int,
        seed: int = 0,
        indices: Sequence[int] | None = None,
    ) -> None:
        self.indices = list(range(len(dataset))) if indices is None else [int(i) for i in indices]
        if not self.indices:
            raise ValueError("FramePromptSource: the dataset (or `indices`) is empty; nothing to sample prompts from")
        if samples_per_step < 1:
            raise ValueError(f"FramePromptSource: samples_per_step={samples_per_step}, expected >= 1")
        self.dataset, self.to_batch, self.samples_per_step = dataset, to_batch, samples_per_step
        self.generator = torch.Generator().manual_seed(seed)

    def __iter__(self) -> Iterator[PromptBatch]:
        order: list[int] = []
        while True:
            while len(order) < self.samples_per_step:
                order += [self.indices[i] for i in torch.randperm(len(self.indices), generator=self.generator)]
            picked, order = order[: self.samples_per_step], order[self.samples_per_step :]
            yield self.to_batch([self.dataset[i] for i in picked])


def text_prompt_batcher(tokenizer: Any, prompt_key: str = "prompt") -> Callable[[list[dict]], PromptBatch]:
    """`to_batch` for text-only rows `{"prompt": str, <column>: value, ...}`: left-padded token ids.

    Prompts are complete texts (chat template already applied), tokenised as the policy's
    (`tokenizer.encode_prompts`: no special tokens added, as TRL does). Every other key of the rows becomes
    a reward column.
    """

    def to_batch(rows: list[dict]) -> PromptBatch:
        for row in rows:
            if not isinstance(row.get(prompt_key), str):
                raise ValueError(f"text_prompt_batcher: row {row!r} has no string {prompt_key!r} field")
        prompts = [row[prompt_key] for row in rows]
        input_ids, attention_mask = encode_prompts(tokenizer, prompts)
        columns = {key: [row.get(key) for row in rows] for key in rows[0] if key != prompt_key}
        return PromptBatch({"input_ids": input_ids, "attention_mask": attention_mask}, prompts, columns)

    return to_batch


# ----------------------------------------------------------------------------------------------------------
# The math: pure functions on tensors (tested against hand-computed values)
# ----------------------------------------------------------------------------------------------------------


def group_advantages(
    rewards: Tensor, num_generations: int, scale_rewards: str = "group", eps: float = STD_EPS
) -> tuple[Tensor, Tensor]:
    """Group-relative advantages, as TRL computes them.

    rewards: (B*N,) float, the N responses of a prompt contiguous; NaN = unscorable (advantage 0, left out
    of the group's mean and std). Returns `(advantages (B*N,), std (B*N,))` where
    `advantages = (r - group mean) / (std + eps)` and std is the unbiased std of the group
    ("group"), of the whole batch ("batch"), or not applied ("none"; std still returned for logging).
    """
    if rewards.dim() != 1 or rewards.numel() % num_generations:
        raise ValueError(
            f"group_advantages: rewards of shape {tuple(rewards.shape)} is not (B * num_generations,) "
            f"with num_generations={num_generations}"
        )
    grouped = rewards.view(-1, num_generations)
    mean = torch.nanmean(grouped, dim=1, keepdim=True)
    group_std = _nanstd(grouped, dim=1).expand_as(grouped).reshape(-1)
    advantages = (grouped - mean).reshape(-1)
    std = _nanstd(rewards, dim=0).expand_as(rewards) if scale_rewards == "batch" else group_std
    if scale_rewards != "none":
        advantages = advantages / (std + eps)
    return torch.nan_to_num(advantages, nan=0.0), std


def _nanstd(x: Tensor, dim: int) -> Tensor:
    """Unbiased standard deviation along `dim` ignoring NaNs (keepdim); 0 where fewer than 2 values."""
    count = (~torch.isnan(x)).sum(dim=dim, keepdim=True)
    mean = torch.nanmean(x, dim=dim, keepdim=True)
    sq = torch.nansum((x - mean) ** 2, dim=dim, keepdim=True)
    return torch.where(count > 1, (sq / (count - 1).clamp(min=1)).sqrt(), torch.zeros_like(sq))


def per_token_kl(logps: Tensor, ref_logps: Tensor) -> Tensor:
    """k3 estimator of KL(pi_theta || pi_ref) per token: `exp(ref - logp) - (ref - logp) - 1` (>= 0)."""
    delta = ref_logps - logps
    return torch.exp(delta) - delta - 1


def clipped_objective(logps: Tensor, old_logps: Tensor, advantages: Tensor, epsilon: float) -> tuple[Tensor, Tensor]:
    """PPO/GRPO clipped surrogate per token: `min(ratio * A, clip(ratio, 1-eps, 1+eps) * A)`.

    logps, old_logps: (B, C) log-probs of the completion tokens; advantages: (B,) one per completion.
    Returns `(objective (B, C), ratio (B, C))`.
    """
    ratio = torch.exp(logps - old_logps)
    adv = advantages.unsqueeze(1)
    objective = torch.min(ratio * adv, torch.clamp(ratio, 1 - epsilon, 1 + epsilon) * adv)
    return objective, ratio


def grpo_loss(
    logps: Tensor,
    old_logps: Tensor,
    ref_logps: Tensor | None,
    advantages: Tensor,
    mask: Tensor,
    epsilon: float,
    beta: float,
    loss_type: str = "dapo",
    normalizer: float | None = None,
) -> tuple[Tensor, dict[str, Tensor]]:
    """The GRPO loss of (a micro-batch of) completions and its per-token statistics.

    logps, old_logps, ref_logps: (B, C); advantages: (B,); mask: (B, C), 1 on completion tokens up to and
    including the first EOS. `per_token_loss = -(clipped objective - beta * kl)`, reduced by `loss_type`:
    "dapo" sums the masked tokens and divides by `normalizer` (default: this batch's token count);
    "grpo" sums each completion's token mean and divides by `normalizer` (default: this batch's size).
    With micro-batches, pass the whole generation batch's count as `normalizer` so gradients add up to it.
    Returns `(loss, stats)`; stats are detached masked sums: "kl", "clipped", "tokens".
    """
    mask = mask.to(logps.dtype)
    objective, ratio = clipped_objective(logps, old_logps, advantages, epsilon)
    per_token_loss = -objective
    kl = per_token_kl(logps, ref_logps) if ref_logps is not None and beta != 0.0 else torch.zeros_like(logps)
    per_token_loss = per_token_loss + beta * kl
    if loss_type == "dapo":
        loss = (per_token_loss * mask).sum() / (normalizer if normalizer is not None else mask.sum().clamp(min=1.0))
    elif loss_type == "grpo":
        per_sequence = (per_token_loss * mask).sum(-1) / mask.sum(-1).clamp(min=1.0)
        loss = per_sequence.sum() / (normalizer if normalizer is not None else logps.shape[0])
    else:
        raise ValueError(f"grpo_loss: loss_type={loss_type!r}, expected one of {LOSS_TYPES}")
    adv = advantages.unsqueeze(1)
    clipped = ((ratio < 1 - epsilon) & (adv < 0)) | ((ratio > 1 + epsilon) & (adv > 0))  # TRL's region clip
    stats = {
        "kl": (kl * mask).sum().detach(),
        "clipped": (clipped.to(mask.dtype) * mask).sum().detach(),
        "tokens": mask.sum().detach(),
    }
    return loss, stats


def completion_mask(completion_ids: Tensor, eos_token_ids: Sequence[int]) -> Tensor:
    """(B, C) long: 1 up to and including each row's first EOS token, 0 after it (all 1 if no EOS)."""
    is_eos = torch.isin(completion_ids, torch.tensor(list(eos_token_ids), device=completion_ids.device))
    first_eos = torch.where(is_eos.any(dim=1), is_eos.int().argmax(dim=1), completion_ids.shape[1])
    positions = torch.arange(completion_ids.shape[1], device=completion_ids.device)
    return (positions.unsqueeze(0) <= first_eos.unsqueeze(1)).long()


# ----------------------------------------------------------------------------------------------------------
# The model side: log-probs, the reference, generation, rewards
# ----------------------------------------------------------------------------------------------------------


def _accepts_logits_to_keep(model: nn.Module) -> bool:
    """Whether the (base) model's forward takes `logits_to_keep` (transformers causal LMs do)."""
    base = model.get_base_model() if hasattr(model, "get_base_model") else model
    return "logits_to_keep" in inspect.signature(base.forward).parameters


def token_logps(
    model: nn.Module,
    input_ids: Tensor,
    attention_mask: Tensor,
    extras: dict[str, Tensor],
    num_completion_tokens: int,
    temperature: float,
    logits_to_keep: bool = False,
) -> Tensor:
    """Log-probs (B, C) of the last C tokens of `input_ids` (B, P + C) under `model`, logits / temperature.

    Matches the sampling distribution (TRL divides by the temperature too). `logits_to_keep` asks the model
    for the last C + 1 positions only (saves the LM head over the prompt).
    """
    kwargs = {"logits_to_keep": num_completion_tokens + 1} if logits_to_keep else {}
    logits = model(input_ids=input_ids, attention_mask=attention_mask, **extras, **kwargs).logits
    logits = logits[:, -(num_completion_tokens + 1) : -1].float() / temperature
    targets = input_ids[:, -num_completion_tokens:]
    return torch.gather(logits, -1, targets.unsqueeze(-1)).squeeze(-1) - torch.logsumexp(logits, dim=-1)


# peft parameters that `disable_adapter()` switches off (LoRA, modules_to_save, trainable vocabulary rows)
ADAPTER_PARAM_MARKERS = ("lora_", "modules_to_save", "trainable_tokens_")


def freeze_all_but_adapters(model: nn.Module) -> list[str]:
    """Make only the peft adapter parameters trainable (so that adapter-disabled = the frozen SFT model).

    Returns the names of the parameters it froze.
    """
    frozen = []
    for name, param in model.named_parameters():
        if param.requires_grad and not any(marker in name for marker in ADAPTER_PARAM_MARKERS):
            param.requires_grad_(False)
            frozen.append(name)
    return frozen


class Reference:
    """The frozen reference policy pi_ref (the SFT model).

    A model with `disable_adapter()` (peft, or `MobileVLAModel` with LoRA): the same weights with the
    adapter disabled, no second copy; then every trainable parameter must belong to the adapter
    (otherwise updates would leak into the reference: see `freeze_all_but_adapters`).
    Any other model: a deep copy, frozen, made at construction (before any update), or `frozen` when given
    (the SFT model itself, for a run resumed from its own checkpoint).
    """

    def __init__(self, model: nn.Module, frozen: nn.Module | None = None) -> None:
        names = [name for name, _ in model.named_parameters()]
        has_adapter = any(marker in name for name in names for marker in ADAPTER_PARAM_MARKERS)
        self.uses_adapter = hasattr(model, "disable_adapter") and has_adapter
        if self.uses_adapter:
            leaking = [
                name
                for name, param in model.named_parameters()
                if param.requires_grad and not any(marker in name for marker in ADAPTER_PARAM_MARKERS)
            ]
            if leaking:
                raise ValueError(
                    f"GRPO reference = the model with its adapter disabled, but {len(leaking)} trainable "
                    f"parameters are outside the adapter (e.g. {leaking[:3]}); their updates would change the "
                    "reference too. Freeze them (grpo.freeze_all_but_adapters(model)) or train without LoRA."
                )
        if self.uses_adapter:
            self.frozen = None
        else:
            self.frozen = (copy.deepcopy(model) if frozen is None else frozen).requires_grad_(False)

    def context(self, model: nn.Module) -> tuple[nn.Module, contextlib.AbstractContextManager]:
        """`(module to call, context to call it in)` that computes the reference's outputs."""
        if self.uses_adapter:
            return model, model.disable_adapter()
        self.frozen.train(model.training)
        return self.frozen, contextlib.nullcontext()


class Groups(NamedTuple):
    """B prompts x N responses, flattened to B*N rows, the N responses of a prompt contiguous.

    prompt_ids, prompt_mask: (B*N, P); completion_ids, completion_mask: (B*N, C); extras: the prompt
    batch's extra tensors repeated to B*N rows; prompts, completions: B*N texts; reward_columns: name ->
    B*N values.
    """

    prompt_ids: Tensor
    prompt_mask: Tensor
    completion_ids: Tensor
    completion_mask: Tensor
    extras: dict[str, Tensor]
    prompts: list[str]
    completions: list[str]
    reward_columns: dict[str, list]


def eos_token_id(tokenizer: Any) -> int:
    """The token id that ends a completion: the tokenizer's EOS (error if it has none)."""
    if tokenizer.eos_token_id is None:
        raise ValueError(f"{type(tokenizer).__name__} has no eos_token; GRPO needs one to end completions")
    return int(tokenizer.eos_token_id)


def pad_token_id(tokenizer: Any) -> int:
    """The token id that pads completions: the tokenizer's PAD, else its EOS."""
    return int(tokenizer.pad_token_id) if tokenizer.pad_token_id is not None else eos_token_id(tokenizer)


@torch.no_grad()
def generate_groups(model: nn.Module, tokenizer: Any, batch: PromptBatch, cfg: GRPOConfig,
                    num_generations: int | None = None) -> Groups:
    """Sample `num_generations` (default `cfg.num_generations`) responses for each prompt of `batch`, all B*N in
    ONE `generate` call.

    `num_return_sequences=N` lets the model encode each prompt's images once; rows come out as
    prompt i, sample j -> row i*N + j (transformers' and `MobileVLAModel`'s order).
    """
    n = cfg.num_generations if num_generations is None else num_generations
    extras = dict(batch.model_inputs)
    prompt_ids, prompt_mask = extras.pop("input_ids"), extras.pop("attention_mask")
    if prompt_mask.shape[1] and bool((prompt_mask[:, -1] == 0).any()):
        raise ValueError("PromptBatch.model_inputs['input_ids'] must be LEFT-padded (attention_mask[:, -1] has 0)")
    eos, pad = eos_token_id(tokenizer), pad_token_id(tokenizer)
    was_training = model.training
    model.eval()
    output = model.generate(
        input_ids=prompt_ids,
        attention_mask=prompt_mask,
        **extras,
        do_sample=True,
        temperature=cfg.temperature,
        top_p=cfg.top_p,
        top_k=cfg.top_k,
        max_new_tokens=cfg.max_completion_length,
        num_return_sequences=n,
        pad_token_id=pad,
        eos_token_id=eos,
        **cfg.generation_kwargs,
    )
    model.train(was_training)
    completion_ids = output[:, prompt_ids.shape[1] :]
    mask = completion_mask(completion_ids, [eos])
    completions = decode_completions(tokenizer, completion_ids, mask)  # the policy's decoding rule
    columns = {key: [v for v in values for _ in range(n)] for key, values in batch.reward_columns.items()}
    prompts = [p for p in batch.prompts for _ in range(n)]
    repeat = {key: value.repeat_interleave(n, dim=0) for key, value in extras.items()}
    return Groups(
        prompt_ids.repeat_interleave(n, dim=0), prompt_mask.repeat_interleave(n, dim=0), completion_ids, mask,
        repeat, prompts, completions, columns,
    )


def score_completions(reward_funcs: Sequence[RewardFunc], groups: Groups) -> Tensor:
    """(B*N, K) float rewards, one column per function; `None` -> NaN. Rejects malformed outputs."""
    n_rows = len(groups.completions)
    ids = [row[mask.bool()].tolist() for row, mask in zip(groups.completion_ids, groups.completion_mask, strict=True)]
    columns = []
    for func in reward_funcs:
        values = func(prompts=groups.prompts, completions=groups.completions, completion_ids=ids, **groups.reward_columns)
        if not isinstance(values, (list, tuple)) or len(values) != n_rows:
            got = f"{type(values).__name__} of length {len(values)}" if hasattr(values, "__len__") else repr(values)
            raise ValueError(f"reward function {_name(func)} returned {got}; expected a list of {n_rows} floats")
        try:
            column = [math.nan if v is None else float(v) for v in values]
        except (TypeError, ValueError) as exc:
            raise ValueError(f"reward function {_name(func)} returned a non-number: {exc}") from exc
        if any(math.isinf(v) for v in column):
            raise ValueError(f"reward function {_name(func)} returned an infinite reward")
        columns.append(column)
    return torch.tensor(columns, dtype=torch.float32).T.reshape(n_rows, len(reward_funcs))


def _name(func: Callable) -> str:
    return getattr(func, "__name__", type(func).__name__)


def effective_reward_weights(cfg: GRPOConfig, n_funcs: int) -> Tensor:
    """(K,) weight per reward function: `reward_weights` (default 1) times `reward_switches` (default on)."""
    weights = [1.0] * n_funcs if cfg.reward_weights is None else [float(w) for w in cfg.reward_weights]
    switches = [True] * n_funcs if cfg.reward_switches is None else [bool(s) for s in cfg.reward_switches]
    if len(weights) != n_funcs or len(switches) != n_funcs:
        raise ValueError(
            f"GRPOConfig: {n_funcs} reward functions but {len(weights)} reward_weights and "
            f"{len(switches)} reward_switches"
        )
    return torch.tensor([w if s else 0.0 for w, s in zip(weights, switches, strict=True)], dtype=torch.float32)


def total_rewards(rewards_per_func: Tensor, weights: Tensor) -> Tensor:
    """(R, K) rewards per function and (K,) weights -> (R,) weighted sums; NaN where no function scored the row
    (unscorable: advantage 0)."""
    rewards = (rewards_per_func * weights).nansum(dim=1)
    rewards[torch.isnan(rewards_per_func).all(dim=1)] = math.nan
    return rewards


# ----------------------------------------------------------------------------------------------------------
# The loop
# ----------------------------------------------------------------------------------------------------------


def train_grpo(
    model: nn.Module,
    tokenizer: Any,
    prompt_source: PromptSource,
    reward_funcs: Sequence[RewardFunc],
    cfg: GRPOConfig,
    save_fn: Callable[[int], None] | None = None,
    generate_fn: Callable[[nn.Module, Any, PromptBatch, GRPOConfig], Groups] = generate_groups,
    first_step: int = 1,
    reference_model: nn.Module | None = None,
    processes: SingleProcess | None = None,
    on_log: Callable[[dict[str, float]], None] | None = None,
) -> list[dict[str, float]]:
    """Run GRPO steps `first_step..cfg.max_steps` on `model` in place; returns the per-step logs (also JSONL / stdout).

    model: trainable parameters = those with `requires_grad` (the LoRA adapter for a peft model).
    save_fn(step): called every `cfg.save_steps` steps and after the last one (the policy wrapper saves a
    LeRobot `pretrained_model` directory). generate_fn: the group sampler (the hook for online rollouts).
    Seeds torch's global RNG with `cfg.seed`; the learning rate is constant (the paper names no schedule).
    first_step > 1 continues a run that saved after step `first_step - 1` (the caller restores the weights
    and passes a fresh `cfg.seed`; the optimiser's moments restart). reference_model: pi_ref for a model
    without adapter (default: a frozen copy of `model` as it is now; a resumed run passes the SFT model).
    processes: `distributed.AcceleratedProcesses` under `accelerate launch` (`prompt_source` then yields this rank's
    share of each step's groups; the logs and the history are the global batch's), default one process.
    on_log(record): called on rank 0 with each step's log record (e.g. W&B, `stage.wandb_logger`).
    """
    if not 1 <= first_step <= cfg.max_steps:
        raise ValueError(f"train_grpo: first_step={first_step}, expected 1 <= first_step <= max_steps={cfg.max_steps}")
    if not reward_funcs:
        raise ValueError("train_grpo: reward_funcs is empty; GRPO needs at least one reward function")
    processes = processes or SingleProcess()
    torch.manual_seed(processes.seed_for(cfg.seed))
    weights = effective_reward_weights(cfg, len(reward_funcs))
    reward_names = [_name(f) for f in reward_funcs]
    params = [p for p in model.parameters() if p.requires_grad]
    if not params:
        raise ValueError("train_grpo: the model has no parameter with requires_grad=True")
    optimizer = torch.optim.AdamW(
        params, lr=cfg.learning_rate, betas=cfg.adam_betas, weight_decay=cfg.weight_decay
    )
    reference = Reference(model, reference_model) if cfg.beta != 0.0 else None
    train_model, optimizer = processes.prepare(model, optimizer)  # the reference and generation stay unwrapped
    keep_logits = _accepts_logits_to_keep(model)
    log_file = _open_log(cfg.log_path if processes.is_main else None)
    batches = iter(prompt_source)
    history: list[dict[str, float]] = []
    model.train()

    for step in (bar := tqdm(range(first_step, cfg.max_steps + 1), desc="GRPO", disable=not (cfg.progress and processes.is_main))):
        t0 = time.perf_counter()

        # 1-2. N responses per prompt in one batch, then every reward function on every response
        groups = generate_fn(model, tokenizer, next(batches), cfg)
        generation_time_s = time.perf_counter() - t0
        rewards_per_func = score_completions(reward_funcs, groups)  # (B*N, K)
        rows_here = slice(processes.rank * len(groups.completions), (processes.rank + 1) * len(groups.completions))
        rewards_per_func = processes.gather(rewards_per_func)  # the global batch's, in rank order
        rewards = total_rewards(rewards_per_func, weights)

        # 3. group-relative advantages
        advantages, reward_std = group_advantages(rewards, cfg.num_generations, cfg.scale_rewards)
        advantages = advantages[rows_here]

        # 4. reference log-probs, no gradient
        input_ids = torch.cat([groups.prompt_ids, groups.completion_ids], dim=1)
        attention_mask = torch.cat([groups.prompt_mask, groups.completion_mask], dim=1)
        mask = groups.completion_mask
        n_tokens = groups.completion_ids.shape[1]
        chunks = _chunks(input_ids.shape[0], cfg.micro_batch_size)

        def logps_of(module: nn.Module, rows: slice) -> Tensor:  # called within this step only
            extras = {key: value[rows] for key, value in groups.extras.items()}  # noqa: B023
            return token_logps(
                module, input_ids[rows], attention_mask[rows], extras, n_tokens, cfg.temperature, keep_logits  # noqa: B023
            )

        with torch.no_grad():
            ref_logps = None
            if reference is not None:
                ref_module, ref_context = reference.context(model)
                with ref_context:
                    ref_logps = torch.cat([logps_of(ref_module, r) for r in chunks])

        # 5. one clipped-objective update on this generation batch (old_logps = the detached logps: ratio 1)
        normalizer = processes.denominator(float(mask.sum().clamp(min=1)) if cfg.loss_type == "dapo" else float(mask.shape[0]))
        optimizer.zero_grad(set_to_none=True)
        sums = {"loss": 0.0, "kl": 0.0, "clipped": 0.0, "tokens": 0.0}
        for rows in chunks:
            with processes.no_sync(train_model) if rows != chunks[-1] else contextlib.nullcontext():
                logps = logps_of(train_model, rows)  # the last micro-batch's backward reduces the gradients
                ref = None if ref_logps is None else ref_logps[rows]
                loss, stats = grpo_loss(
                    logps, logps.detach(), ref, advantages[rows], mask[rows], cfg.epsilon, cfg.beta, cfg.loss_type, normalizer
                )
                processes.backward(loss)
            sums["loss"] += loss.item()
            for key in ("kl", "clipped", "tokens"):
                sums[key] += stats[key].item()
        sums = {key: processes.mean(value) if key == "loss" else processes.total(value) for key, value in sums.items()}
        grad_norm = processes.clip_grad_norm_(params, cfg.max_grad_norm)
        optimizer.step()
        totals = {"loss": sums["loss"], "kl": sums["kl"] / max(sums["tokens"], 1.0),
                  "clipped": sums["clipped"] / max(sums["tokens"], 1.0), "grad_norm": float(grad_norm)}

        # logs
        record = {"step": step}
        for k, name in enumerate(reward_names):
            record[f"rewards/{name}"] = _nanmean(rewards_per_func[:, k])
        record.update(
            reward=_nanmean(rewards),
            reward_std=_nanmean(reward_std),
            frac_reward_zero_std=_zero_std_share(rewards, cfg.num_generations),
            kl=totals["kl"],
            clip_ratio=totals["clipped"],
            completion_length=float(processes.gather(groups.completion_mask.sum(dim=1).float()).mean()),
            loss_length=float(processes.gather(mask.sum(dim=1).float()).mean()),  # tokens a completion gives the loss
            loss=totals["loss"],
            grad_norm=totals["grad_norm"],
            step_time_s=time.perf_counter() - t0,
            generation_time_s=generation_time_s,
        )
        history.append(record)
        if processes.is_main:
            _write_log(log_file, record, bar, step, cfg.log_every)
            if on_log is not None:
                on_log(record)
        if save_fn is not None and ((cfg.save_steps and step % cfg.save_steps == 0) or step == cfg.max_steps):
            processes.save(save_fn, step)

    if log_file is not None:
        log_file.close()
    return history


def _chunks(n_rows: int, size: int | None) -> list[slice]:
    size = size or n_rows
    return [slice(start, min(start + size, n_rows)) for start in range(0, n_rows, size)]


def _nanmean(x: Tensor) -> float:
    value = torch.nanmean(x.float()).item()
    return 0.0 if math.isnan(value) else value


def _zero_std_share(rewards: Tensor, num_generations: int) -> float:
    """Share of groups whose rewards are all equal (no learning signal), as TRL's `frac_reward_zero_std`."""
    group_std = _nanstd(rewards.view(-1, num_generations), dim=1)
    return float(torch.isclose(group_std, torch.zeros_like(group_std)).float().mean())


def _open_log(path: str | Path | None):
    if path is None:
        return None
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return path.open("a", encoding="utf-8")


def _write_log(log_file, record: dict, bar, step: int, log_every: int) -> None:
    if log_file is not None:
        log_file.write(json.dumps(record) + "\n")
        log_file.flush()
    bar.set_postfix(reward=f"{record['reward']:.3f}", kl=f"{record['kl']:.4f}")
    if log_every and step % log_every == 0:
        tqdm.write(" ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in record.items()))


def config_to_dict(cfg: GRPOConfig) -> dict[str, Any]:
    """The config as a JSON-able dict (for checkpoints and model cards)."""
    out = asdict(cfg)
    out["log_path"] = None if cfg.log_path is None else str(cfg.log_path)
    for key in ("reward_weights", "reward_switches", "adam_betas"):
        out[key] = None if out[key] is None else list(out[key])
    return out
