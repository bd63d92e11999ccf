"""One GRPO step (`train_grpo`, 2 iterations, micro-batches, KL to the adapter-disabled reference) of a tiny LoRA
Llama on fixed groups, as one process or as each rank under `accelerate launch`:

    python grpo_one_step.py OUT.safetensors              # the one-process update (what the test compares with)
    accelerate launch --multi_gpu --num_processes 2 grpo_one_step.py OUT.safetensors

The groups are fixed (each completion a function of its prompt and sample index, EOS at varying places so the
ranks hold different token counts); every rank takes its share of the global batch through
`distributed.shared_source`. Rank 0 writes the adapter weights after the step and the step's log record."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import torch
from peft import LoraConfig, get_peft_model
from safetensors.torch import save_file
from transformers import LlamaConfig, LlamaForCausalLM

from lerobot_mobilevla.model.tokenizer import load_tiny_tokenizer
from lerobot_mobilevla.rl.distributed import processes_from_environment, shared_source
from lerobot_mobilevla.rl.grpo import Groups, GRPOConfig, completion_mask, text_prompt_batcher, train_grpo

PROMPTS = ["go to the red cube", "go to the blue cube", "go to the green cube", "go to the black cube"]
COMPLETION_TOKENS = 6


def fixed_groups(model, tokenizer, batch, cfg: GRPOConfig) -> Groups:
    """N completions per prompt, each drawn from a generator seeded by (prompt, sample index) alone."""
    n, eos = cfg.num_generations, tokenizer.eos_token_id
    rows = []
    for prompt in batch.prompts:
        for j in range(n):
            generator = torch.Generator().manual_seed(PROMPTS.index(prompt) * 100 + j)
            ids = torch.randint(10, len(tokenizer), (COMPLETION_TOKENS,), generator=generator)
            ids[2 + (PROMPTS.index(prompt) * j) % (COMPLETION_TOKENS - 2)] = eos  # ranks: 21 and 25 tokens
            rows.append(ids)
    completion_ids = torch.stack(rows)
    prompt_ids, prompt_mask = batch.model_inputs["input_ids"], batch.model_inputs["attention_mask"]
    return Groups(prompt_ids.repeat_interleave(n, 0), prompt_mask.repeat_interleave(n, 0), completion_ids,
                  completion_mask(completion_ids, [eos]), {}, [p for p in batch.prompts for _ in range(n)],
                  tokenizer.batch_decode(completion_ids), {})


def even_tokens(prompts, completions, completion_ids, **_):
    """A reward that varies within a group: the share of even token ids up to the EOS."""
    return [sum(1 for t in ids if t % 2 == 0) / len(ids) for ids in completion_ids]


def one_step(processes) -> tuple[dict[str, torch.Tensor], dict]:
    tokenizer = load_tiny_tokenizer()
    torch.manual_seed(0)
    llama = LlamaForCausalLM(LlamaConfig(vocab_size=len(tokenizer), hidden_size=32, intermediate_size=64, num_hidden_layers=2,
                                         num_attention_heads=2, num_key_value_heads=2, initializer_range=0.2,
                                         pad_token_id=tokenizer.pad_token_id, eos_token_id=tokenizer.eos_token_id))
    model = get_peft_model(llama, LoraConfig(r=4, lora_alpha=8, lora_dropout=0.0, target_modules=["q_proj", "v_proj", "down_proj"]))
    # the tiny tokenizer gives these prompts one length: no padding, so each rank's positions are the global batch's
    encoded = [tokenizer(p, add_special_tokens=False)["input_ids"] for p in PROMPTS]
    assert len({len(ids) for ids in encoded}) == 1, encoded
    cfg = GRPOConfig(num_generations=3, samples_per_step=len(PROMPTS), max_steps=1, max_completion_length=COMPLETION_TOKENS,
                     micro_batch_size=2, beta=0.1, learning_rate=5e-2, progress=False, log_every=0)
    batch = text_prompt_batcher(tokenizer)([{"prompt": p} for p in PROMPTS])
    history = train_grpo(model, tokenizer, shared_source(iter(lambda: batch, None), processes), [even_tokens], cfg,
                         generate_fn=fixed_groups, processes=processes)
    adapter = {name: p.detach().clone().contiguous() for name, p in model.named_parameters() if p.requires_grad}
    return adapter, history[0]


if __name__ == "__main__":
    processes = processes_from_environment()
    adapter, record = one_step(processes)
    if processes.is_main:
        out = Path(sys.argv[1])
        save_file(adapter, out)
        out.with_suffix(".json").write_text(json.dumps({**record, "world_size": processes.world_size}))
