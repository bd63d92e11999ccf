"""LoRA on the LLM of a `MobileVLAModel` through peft."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from .config import LoraSettings

if TYPE_CHECKING:
    from .vla import MobileVLAModel


def apply_lora(model: MobileVLAModel, settings: dict[str, Any] | LoraSettings) -> MobileVLAModel:
    """Wrap `model.llm` in a peft `PeftModel` with LoRA adapters (in place; returns `model`).

    settings: `LoraSettings` fields (the policy config's `lora_*`). Afterwards only the adapters are
    trainable inside the LLM (its base weights are frozen); the encoders keep the freezing the model
    config asked for, projectors and the point encoder stay trainable unless frozen there.
    `model.disable_adapter()` then gives the base model (the GRPO reference). The vocabulary rows
    `adopt_tokenizer` added (`model.config.new_token_ids`: placeholders, CoT tags, pad) train too, as peft
    trainable tokens of the input embedding and (untied) LM head: a few rows, not the 2 x 128K x 4096 of
    `modules_to_save`. A no-op when `settings.enabled` is false or when the LLM already has adapters.
    """
    from peft import LoraConfig, PeftModel, get_peft_model

    if isinstance(settings, dict):
        settings = LoraSettings(**{**settings, "target_modules": tuple(settings.get("target_modules", LoraSettings.target_modules))})
    if not settings.enabled or isinstance(model.llm, PeftModel):
        return model
    rows = list(model.config.new_token_ids)
    trainable_tokens = None
    if rows:
        trainable_tokens = {"embed_tokens": rows}
        if not model.llm.config.tie_word_embeddings:
            trainable_tokens["lm_head"] = rows
    lora_config = LoraConfig(
        r=settings.r,
        lora_alpha=settings.alpha,
        lora_dropout=settings.dropout,
        target_modules=list(settings.target_modules),
        trainable_token_indices=trainable_tokens,
        bias="none",
        task_type="CAUSAL_LM",
    )
    model.llm = get_peft_model(model.llm, lora_config)
    model.train(model.training)  # new adapter modules are created in train mode (active dropout)
    return model
