"""The same GRPO loop on the project's MobileVLAModel (tiny preset): RGB, depth and point tensors ride
along in `model_inputs`, the reference is the model with its LoRA disabled."""

import pytest
import torch

from lerobot_mobilevla.model.config import LoraSettings, tiny
from lerobot_mobilevla.model.lora import apply_lora
from lerobot_mobilevla.model.vla import MobileVLAModel
from lerobot_mobilevla.rl.grpo import GRPOConfig, PromptBatch, Reference, freeze_all_but_adapters, train_grpo

FRAMES = 4  # RGB frames per prompt (a policy's num_frames)


def _multimodal_source(tokenizer, cfg, batch_size=2):
    """Endless batches of chat prompts with every placeholder, plus random RGB / depth / points."""
    counts = cfg.placeholder_counts(FRAMES)
    content = "<image>" * counts["image"] + "<depth>" * counts["depth"] + "<points>" * counts["points"] + "go to the red cube"
    text = tokenizer.apply_chat_template([{"role": "user", "content": content}], tokenize=False, add_generation_prompt=True)
    enc = tokenizer([text] * batch_size, return_tensors="pt", padding=True, add_special_tokens=False)
    g = torch.Generator().manual_seed(0)
    while True:
        inputs = {
            "input_ids": enc.input_ids,
            "attention_mask": enc.attention_mask,
            "pixel_values": torch.rand(batch_size, FRAMES, 3, cfg.image_size, cfg.image_size, generator=g),
            "depth_values": torch.rand(batch_size, 1, cfg.depth_size, cfg.depth_size, generator=g) * 5.0,
            "point_values": torch.randn(batch_size, cfg.num_points, 3, generator=g),
        }
        yield PromptBatch(inputs, [text] * batch_size, {})


def _even_first_token_reward(prompts, completions, completion_ids, **_):
    return [float(ids[0] % 2 == 0) for ids in completion_ids]


def test_grpo_on_the_multimodal_model(tokenizer):
    torch.manual_seed(0)
    cfg = tiny()
    model = apply_lora(MobileVLAModel(cfg), LoraSettings(enabled=True, dropout=0.0))  # the paper's r=16, alpha=32
    with pytest.raises(ValueError, match="outside the adapter"):
        Reference(model)  # the projectors are trainable after apply_lora: they would leak into the reference
    freeze_all_but_adapters(model)

    probe = next(_multimodal_source(tokenizer, cfg))
    with torch.no_grad(), model.disable_adapter():
        before = model(**probe.model_inputs).logits
    grpo = GRPOConfig(num_generations=4, samples_per_step=2, max_steps=2, max_completion_length=6,
                      learning_rate=5e-2, progress=False, log_every=0)
    history = train_grpo(model, tokenizer, _multimodal_source(tokenizer, cfg), [_even_first_token_reward], grpo)

    assert len(history) == 2 and history[-1]["kl"] > 0
    with torch.no_grad():
        with model.disable_adapter():
            torch.testing.assert_close(model(**probe.model_inputs).logits, before)
        assert not torch.allclose(model(**probe.model_inputs).logits, before)
