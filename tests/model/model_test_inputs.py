"""Input builders for the model tests: random modality tensors and chat prompts with placeholders."""

from __future__ import annotations

import torch

FRAMES = 4  # RGB frames per sample (the policy config's num_frames in a policy)


def modality_inputs(cfg, batch: int, seed: int = 0) -> dict[str, torch.Tensor]:
    """Random pixel (B, T, 3, 64, 64) in [0, 1], depth (B, 1, 48, 48) metres and points (B, N, 3) metres."""
    g = torch.Generator().manual_seed(seed)
    return {
        "pixel_values": torch.rand(batch, FRAMES, 3, 64, 64, generator=g),
        "depth_values": torch.rand(batch, 1, 48, 48, generator=g) * 6.0,
        "point_values": torch.randn(batch, cfg.num_points, 3, generator=g) * 2.0,
    }


def prompt_text(tokenizer, cfg, instruction: str) -> str:
    """The chat-formatted user turn with all placeholders, ending with the assistant header."""
    counts = cfg.placeholder_counts(FRAMES)
    content = "<image>" * counts["image"] + "<depth>" * counts["depth"] + "<points>" * counts["points"] + instruction
    return tokenizer.apply_chat_template([{"role": "user", "content": content}], tokenize=False, add_generation_prompt=True)


def encode_prompts(tokenizer, cfg, instructions: list[str]) -> dict[str, torch.Tensor]:
    """Left-padded `input_ids`/`attention_mask` for chat prompts (placeholders included)."""
    from lerobot_mobilevla.model.tokenizer import encode_prompts as encode

    input_ids, attention_mask = encode(tokenizer, [prompt_text(tokenizer, cfg, s) for s in instructions])
    return {"input_ids": input_ids, "attention_mask": attention_mask}
