"""A tiny over-fit: the model must read the images to tell two identical text prompts apart."""

from __future__ import annotations

import torch
from model_test_inputs import modality_inputs, prompt_text

from lerobot_mobilevla.cot import format_completion, parse_completion
from lerobot_mobilevla.model import MobileVLAModel

TARGETS = [
    format_completion("The red cube is ahead.", 0.5, 0.0, -0.3, "move"),
    format_completion("I reached it.", 0.0, 0.0, 0.0, "stop"),
]


def test_greedy_decoding_reproduces_targets_after_training(cfg, tokenizer):
    torch.manual_seed(0)
    model = MobileVLAModel(cfg)  # the tiny preset: LLM trained fully, SigLIP / depth towers frozen
    prompt = prompt_text(tokenizer, cfg, "go to the red cube")
    prompt_ids = tokenizer(prompt, add_special_tokens=False).input_ids
    rows = [prompt_ids + tokenizer(t, add_special_tokens=False).input_ids + [tokenizer.eos_token_id] for t in TARGETS]
    width = max(map(len, rows))
    input_ids = torch.tensor([[tokenizer.pad_token_id] * (width - len(r)) + r for r in rows])
    attention_mask = (torch.arange(width)[None] >= torch.tensor([[width - len(r)] for r in rows])).long()
    labels = input_ids.masked_fill(torch.arange(width)[None] < torch.tensor([[width - len(r) + len(prompt_ids)] for r in rows]), -100)
    modalities = modality_inputs(cfg, 2, seed=1)
    modalities["depth_values"][1] = modalities["depth_values"][0]  # only the RGB frames differ
    modalities["point_values"][1] = modalities["point_values"][0]

    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=3e-3)
    model.train()
    losses = []
    for _ in range(250):
        loss = model(input_ids=input_ids, attention_mask=attention_mask, labels=labels, **modalities).loss
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
        if loss.item() < 0.01:
            break
    model.eval()
    assert losses[-1] < 0.05 < losses[0], (losses[0], losses[-1], len(losses))

    prompts = torch.tensor([prompt_ids, prompt_ids])
    out = model.generate(input_ids=prompts, attention_mask=torch.ones_like(prompts), max_new_tokens=60, **modalities)
    texts = tokenizer.batch_decode(out[:, prompts.shape[1]:], skip_special_tokens=True)
    assert texts == TARGETS
    assert parse_completion(texts[0]).exact_format and parse_completion(texts[0]).action == "move"
