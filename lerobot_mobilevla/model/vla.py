"""`MobileVLAModel`: RGB/depth/point encoders + projectors + a Llama causal LM, LLaVA style.

Module names follow the LLaVA / VILA (NaVILA) checkpoint layout; `from_navila` loads NaVILA's three folders
and Depth Anything V2 (`navila.py`, with a load report). NaVILA key -> ours:

- `llm.model.*`, `llm.lm_head.*` (LlamaForCausalLM) -> `llm.model.*`, `llm.lm_head.*` (same; after
  `apply_lora`, peft nests them as `llm.base_model.model.model.*` with `...q_proj.base_layer.weight`);
- `vision_tower.vision_tower.vision_model.*` (SigLIP) -> `vision_tower.vision_tower.vision_model.*` (same);
- `mm_projector/` (`layers.{1,2,4}.*`, `mlp_downsample`: 2x2 token merge, LayerNorm / Linear / GELU /
  Linear) -> `mm_projector.layers.*` (`projector.MLPDownsampleProjector`), fed SigLIP's `hidden_states[-2]`,
  every token (NaVILA's `mm_vision_select_layer` / `cls_patch`). The tiny preset uses LLaVA's `mlp2x_gelu`.
- Depth Anything V2's `backbone.*` (Dinov2) -> `depth_tower.backbone.*`; its `neck.*`/`head.*` are unused.
- ours only: `depth_projector.*`, `point_encoder.*`, `point_projector.*` (trained from scratch).

Checkpoints are the policy's (LeRobot's `save_pretrained` / `from_pretrained`, `MobileVLAR1Policy`); the
completions' token log-probs are GRPO's (`rl.grpo.token_logps`, any causal-LM call signature, this one's too).
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import torch
from torch import nn

from .config import MobileVLAModelConfig
from .encoders import DepthTower, PointTransformerEncoder, build_rgb_tower
from .projector import build_projector

MODALITIES = ("image", "depth", "points")
_ARGUMENT = {"image": "pixel_values", "depth": "depth_values", "points": "point_values"}


def positions_from_mask(attention_mask: torch.Tensor) -> torch.Tensor:
    """Position ids (B, L) counting only attended tokens (left padding gets position 0)."""
    return (attention_mask.long().cumsum(-1) - 1).clamp_(min=0)


class MobileVLAModel(nn.Module):
    """The VLA network, free of LeRobot, with the transformers causal-LM call signature.

    Inputs (CONTRACTS.md section 5): `input_ids (B, L)` holding placeholder tokens, `attention_mask (B, L)`,
    `pixel_values (B, T, 3, H, W)` in [0, 1], `depth_values (B, 1, H, W)` metres, `point_values (B, N, 3)`
    metres. Each row must hold exactly as many `<image>` / `<depth>` / `<points>` placeholders as the
    encoder gives tokens (T * tokens_per_image, tokens_per_depth, tokens_per_points), else ValueError.
    """

    def __init__(
        self,
        config: MobileVLAModelConfig,
        *,
        llm: nn.Module | None = None,
        vision_model: nn.Module | None = None,
        depth_backbone: nn.Module | None = None,
    ):
        """Build from `config` with random init (offline). The keyword modules replace the built ones
        (used by `from_navila`; their configs must match `config`)."""
        super().__init__()
        from transformers import LlamaConfig, LlamaForCausalLM

        self.config = config
        if llm is None:
            llm_config = LlamaConfig.from_dict(config.llm)
            llm_config._attn_implementation = config.attn_implementation
            llm = LlamaForCausalLM(llm_config)
        self.llm = llm
        self.vision_tower = build_rgb_tower(config, vision_model)
        self.depth_tower = DepthTower(
            config.depth, config.tokens_per_depth, config.depth_size, config.max_depth_m, backbone=depth_backbone
        )
        self.point_encoder = PointTransformerEncoder(config.points, config.tokens_per_points)
        width = self.llm.config.hidden_size
        self.mm_projector = build_projector(self.vision_tower.hidden_size, width, config.projector_type,
                                            grid_tokens=config.vision_grid_tokens)
        self.depth_projector = build_projector(self.depth_tower.hidden_size, width)
        self.point_projector = build_projector(self.point_encoder.hidden_size, width)
        self._frozen = {
            "vision_tower": config.freeze_vision_tower,
            "depth_tower": config.freeze_depth_tower,
            "point_encoder": config.freeze_point_encoder,
            "llm": config.freeze_llm,
        }
        for name, frozen in self._frozen.items():
            if frozen:
                getattr(self, name).requires_grad_(False)
        self.train(False)

    # ----------------------------------------------------------------------------------------- building
    @classmethod
    def from_navila(cls, config: MobileVLAModelConfig, navila_path: str, depth_path: str, dtype: torch.dtype | None = None,
                    allow_partial: bool = False, llm_gguf: str | None = None) -> tuple[MobileVLAModel, Any]:
        """The pretrained base -> (model, `navila.LoadReport`): NaVILA's checkpoint (hub id or local dir in its
        layout) + Depth Anything V2, or with `llm_gguf` the Llama LLM of that GGUF file alone (`navila.gguf_file`;
        the towers and projectors are then the network's own, new).

        The sizes come from the checkpoints' configs (`navila.navila_network` / `gguf_network`; `config` gives
        ours: towers, tokens); the LLM, SigLIP and Depth Anything's backbone load in `dtype` (None: as
        saved), the projector loads NaVILA's `mm_projector/` tensors into float32 (trained), our depth / point
        towers are new. Missing or shape-mismatched tensors raise a ValueError naming them unless
        `allow_partial`. `MobileVLAModel(model.config)` rebuilds the same architecture offline."""
        from . import navila

        network, parts = navila.load_base(config, navila_path, depth_path, llm_gguf, dtype)
        model = cls(network, llm=parts.llm, vision_model=parts.vision, depth_backbone=parts.depth_backbone)
        if parts.projector_dir is not None:
            navila.load_projector(model.mm_projector, parts.projector, parts.projector_dir, parts.report)
        parts.report.new = navila.new_modules(model, parts.new)
        navila.log_report(parts.report)
        parts.report.check(allow_partial)
        return model, parts.report

    def adopt_tokenizer(self, tokenizer: Any) -> Any:
        """Make a (pretrained, e.g. NaVILA's Llama-3) tokenizer and this model agree; returns the tokenizer.

        Adds what is missing (in place): `<image> <depth> <points>` (and `<pad>` when the tokenizer has no
        pad token) as special tokens, the CoT tags `<think> </think> <answer> </answer>` as plain added
        tokens; grows the LLM's embeddings to `len(tokenizer)` (new rows = the mean embedding); writes the
        token ids, the new vocabulary size and the added rows (`new_token_ids`, which `apply_lora` makes
        trainable) into `self.config` (so a checkpoint rebuilds). Call it before `apply_lora`. A no-op for
        the shipped tiny tokenizer with the tiny preset.
        """
        from tokenizers import AddedToken

        from .tokenizer import DEPTH_TOKEN, IMAGE_TOKEN, PAD, POINTS_TOKEN, TAG_TOKENS

        before = len(tokenizer)
        specials = [t for t in (IMAGE_TOKEN, DEPTH_TOKEN, POINTS_TOKEN) if t not in tokenizer.get_vocab()]
        if specials:
            tokenizer.add_special_tokens({"additional_special_tokens": specials}, replace_extra_special_tokens=False)
        if tokenizer.pad_token is None:
            tokenizer.add_special_tokens({"pad_token": PAD})
        tags = [AddedToken(t, special=False, normalized=False) for t in TAG_TOKENS if t not in tokenizer.get_vocab()]
        if tags:
            tokenizer.add_tokens(tags)
        if len(tokenizer) > self.llm.get_input_embeddings().num_embeddings:
            self.llm.resize_token_embeddings(len(tokenizer))
        added = [i for i in range(before, len(tokenizer)) if i not in self.config.new_token_ids]
        self.config.new_token_ids = sorted(self.config.new_token_ids + added)
        ids = {name: tokenizer.convert_tokens_to_ids(token) for name, token in
               (("image_token_id", IMAGE_TOKEN), ("depth_token_id", DEPTH_TOKEN), ("points_token_id", POINTS_TOKEN))}
        for name, value in {**ids, "pad_token_id": tokenizer.pad_token_id, "eos_token_id": tokenizer.eos_token_id,
                            "bos_token_id": tokenizer.bos_token_id}.items():
            if value is not None:
                setattr(self.config, name, int(value))
        self.config.llm = json.loads(json.dumps(self.llm.config.to_dict()))  # vocab_size updated by the resize
        return tokenizer

    def train(self, mode: bool = True) -> MobileVLAModel:
        """Like `nn.Module.train`, but frozen parts stay in eval mode (no dropout / batch-stat updates)."""
        super().train(mode)
        for name, frozen in self._frozen.items():
            if frozen:
                getattr(self, name).train(False)
        return self

    def unfreeze(self) -> None:
        """Every part trainable (GRPO with `trainable="all"`): the freeze flags of the towers and the LLM cleared."""
        self._frozen = dict.fromkeys(self._frozen, False)
        self.requires_grad_(True)

    # --------------------------------------------------------------------------------------- encoding
    def _run(self, name: str, module: nn.Module, values: torch.Tensor) -> torch.Tensor:
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self._frozen.get(name, False)):
            return module(values)

    def encode_modality(self, modality: str, values: torch.Tensor) -> torch.Tensor:
        """Encode and project one modality: -> (B, K, D_llm) with K its number of placeholders."""
        towers = {"image": ("vision_tower", self.mm_projector), "depth": ("depth_tower", self.depth_projector),
                  "points": ("point_encoder", self.point_projector)}
        if modality not in towers:
            raise ValueError(f"unknown modality {modality!r}; expected one of {MODALITIES}")
        name, projector = towers[modality]
        features = self._run(name, getattr(self, name), values)
        return projector(features.to(next(projector.parameters()).dtype))

    def _token_id(self, modality: str) -> int:
        return {"image": self.config.image_token_id, "depth": self.config.depth_token_id,
                "points": self.config.points_token_id}[modality]

    def embed_inputs(
        self,
        input_ids: torch.Tensor,
        pixel_values: torch.Tensor | None = None,
        depth_values: torch.Tensor | None = None,
        point_values: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Token embeddings (B, L, D) with each modality's features written at its placeholders (in order)."""
        values = {"image": pixel_values, "depth": depth_values, "points": point_values}
        masks = {m: input_ids == self._token_id(m) for m in MODALITIES}
        any_placeholder = masks["image"] | masks["depth"] | masks["points"]
        embeds = self.llm.get_input_embeddings()(input_ids.masked_fill(any_placeholder, self.config.pad_token_id))
        for modality in MODALITIES:
            mask, given = masks[modality], values[modality]
            counts = mask.sum(dim=1)
            if given is None:
                if mask.any():
                    raise ValueError(
                        f"{modality}: input_ids hold <{modality}> placeholders (per row {counts.tolist()}) "
                        f"but no {_ARGUMENT[modality]} was given"
                    )
                continue
            if given.shape[0] != input_ids.shape[0]:
                raise ValueError(
                    f"{modality}: {_ARGUMENT[modality]} has batch {given.shape[0]}, input_ids has {input_ids.shape[0]}"
                )
            features = self.encode_modality(modality, given)
            expected = features.shape[1]
            if (counts != expected).any():
                raise ValueError(
                    f"{modality}: each row of input_ids must hold {expected} <{modality}> placeholders "
                    f"(one per feature token of {_ARGUMENT[modality]} {tuple(given.shape)}), got per row {counts.tolist()}"
                )
            embeds = embeds.masked_scatter(mask.unsqueeze(-1), features.to(embeds.dtype))
        return embeds

    # ---------------------------------------------------------------------------------------- forward
    def forward(
        self,
        input_ids: torch.Tensor,
        attention_mask: torch.Tensor | None = None,
        labels: torch.Tensor | None = None,
        pixel_values: torch.Tensor | None = None,
        depth_values: torch.Tensor | None = None,
        point_values: torch.Tensor | None = None,
        position_ids: torch.Tensor | None = None,
        past_key_values: Any = None,
        use_cache: bool | None = None,
        logits_to_keep: int = 0,
        **kwargs: Any,
    ):
        """-> transformers `CausalLMOutputWithPast` (`loss`, `logits (B, L, V)`, `past_key_values`).

        `loss`: next-token cross-entropy averaged over positions whose label is not -100 (transformers'
        shift: logits at t predict labels at t+1). Position ids count attended tokens only.
        """
        if labels is not None and labels.shape != input_ids.shape:
            raise ValueError(f"labels shape {tuple(labels.shape)} must equal input_ids shape {tuple(input_ids.shape)}")
        if attention_mask is None:
            attention_mask = torch.ones_like(input_ids)
        embeds = self.embed_inputs(input_ids, pixel_values, depth_values, point_values)
        if position_ids is None:
            position_ids = positions_from_mask(attention_mask)
        return self.llm(
            inputs_embeds=embeds,
            attention_mask=attention_mask,
            position_ids=position_ids,
            labels=labels,
            past_key_values=past_key_values,
            use_cache=use_cache,
            logits_to_keep=logits_to_keep,
            **kwargs,
        )

    # ------------------------------------------------------------------------------------- generation
    @torch.no_grad()
    def generate(
        self,
        input_ids: torch.Tensor,
        attention_mask: torch.Tensor | None = None,
        pixel_values: torch.Tensor | None = None,
        depth_values: torch.Tensor | None = None,
        point_values: torch.Tensor | None = None,
        max_new_tokens: int = 96,
        do_sample: bool = False,
        temperature: float = 1.0,
        top_p: float | None = 1.0,
        top_k: int | None = 0,
        num_return_sequences: int = 1,
        use_cache: bool = True,
        eos_token_id: int | None = None,
        pad_token_id: int | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """Autoregressive decoding -> `(B * num_return_sequences, L + new)` ids: the prompt INCLUDED
        (CONTRACTS.md section 5), row i*n + j = sample j of prompt i; the completion is `out[:, L:]`.

        Prompts must be left-padded. Greedy unless `do_sample` (then `temperature`, `top_k`, `top_p` via
        transformers' logits warpers; `generator` makes sampling reproducible). Each row stops after
        `eos_token_id` (default `config.eos_token_id`, kept in the output); later positions are
        `pad_token_id`. Decoding ends when all rows have stopped or after `max_new_tokens`.
        `use_cache=False` recomputes the whole sequence each step (same tokens, slower).
        The placeholder, `<pad>` and `<s>` ids are never generated (their logits are set to -inf), so a
        completion can be appended to a prompt without adding placeholders.
        """
        from transformers.generation.logits_process import (
            LogitsProcessorList,
            TemperatureLogitsWarper,
            TopKLogitsWarper,
            TopPLogitsWarper,
        )

        if attention_mask is None:
            attention_mask = torch.ones_like(input_ids)
        if (attention_mask[:, -1] == 0).any():
            raise ValueError("generate needs left-padded prompts: attention_mask[:, -1] must be 1 for every row")
        if num_return_sequences < 1 or max_new_tokens < 1:
            raise ValueError(f"num_return_sequences and max_new_tokens must be >= 1, got {num_return_sequences}, {max_new_tokens}")
        eos = self.config.eos_token_id if eos_token_id is None else eos_token_id
        pad = self.config.pad_token_id if pad_token_id is None else pad_token_id
        warpers = LogitsProcessorList()
        if do_sample:
            if temperature <= 0:
                raise ValueError(f"temperature must be > 0 when sampling, got {temperature}")
            if temperature != 1.0:
                warpers.append(TemperatureLogitsWarper(temperature))
            if top_k:  # None or 0 = off
                warpers.append(TopKLogitsWarper(top_k))
            if top_p is not None and top_p < 1.0:
                warpers.append(TopPLogitsWarper(top_p))

        banned = torch.tensor([t for t in (self.config.image_token_id, self.config.depth_token_id, self.config.points_token_id,
                                           self.config.pad_token_id, self.config.bos_token_id)
                               if 0 <= t < self.llm.config.vocab_size], dtype=torch.long, device=input_ids.device)
        embeds = self.embed_inputs(input_ids, pixel_values, depth_values, point_values)
        n = num_return_sequences
        ids, mask, embeds = (t.repeat_interleave(n, dim=0) for t in (input_ids, attention_mask, embeds))
        positions = positions_from_mask(mask)
        # Without padding the causal mask is implicit: passing None skips transformers' mask building
        # (about a third of a decode step of the tiny model on CPU).
        padded = not bool(mask.all())
        out = self.llm(inputs_embeds=embeds, attention_mask=mask if padded else None, position_ids=positions,
                       use_cache=use_cache, logits_to_keep=1)
        finished = torch.zeros(ids.shape[0], dtype=torch.bool, device=ids.device)
        new_tokens: list[torch.Tensor] = []
        embed_tokens = self.llm.get_input_embeddings()
        for step in range(max_new_tokens):
            logits = out.logits[:, -1].float()
            logits.index_fill_(1, banned, float("-inf"))
            if do_sample:
                scores = warpers(torch.cat([ids, *[t[:, None] for t in new_tokens]], dim=1), logits)
                token = torch.multinomial(scores.softmax(dim=-1), 1, generator=generator).squeeze(1)
            else:
                token = logits.argmax(dim=-1)
            token = token.masked_fill(finished, pad)
            new_tokens.append(token)
            finished |= token == eos
            if finished.all() or step == max_new_tokens - 1:
                break
            if padded:
                mask = torch.cat([mask, mask.new_ones(mask.shape[0], 1)], dim=1)
            next_position = positions[:, -1:] + 1
            if use_cache:
                positions = next_position
                out = self.llm(input_ids=token[:, None], attention_mask=mask if padded else None,
                               position_ids=positions, past_key_values=out.past_key_values, use_cache=True)
            else:
                positions = torch.cat([positions, next_position], dim=1)
                embeds = torch.cat([embeds, embed_tokens(token[:, None])], dim=1)
                out = self.llm(inputs_embeds=embeds, attention_mask=mask if padded else None, position_ids=positions,
                               use_cache=False, logits_to_keep=1)
        return torch.cat([ids, torch.stack(new_tokens, dim=1)], dim=1)

    # ------------------------------------------------------------------------------------------ LoRA
    @contextmanager
    def disable_adapter(self) -> Iterator[None]:
        """Context manager: run the LLM without its LoRA adapters (the GRPO reference model).

        Only the LLM's adapters are switched off; trainable projectors / point encoder are not reverted.
        Raises RuntimeError when `apply_lora` was not applied.
        """
        from peft import PeftModel

        if not isinstance(self.llm, PeftModel):
            raise RuntimeError("disable_adapter: the LLM has no LoRA adapter; call apply_lora(model) first")
        with self.llm.disable_adapter():
            yield

    def num_parameters(self, trainable_only: bool = False) -> int:
        """Number of (trainable) parameters, tied weights counted once."""
        return sum(p.numel() for p in self.parameters() if p.requires_grad or not trainable_only)
