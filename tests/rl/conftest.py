"""Shared pieces for the GRPO tests: the project's tiny tokenizer and a tiny random-init Llama."""

import pytest
import torch
from peft import LoraConfig, get_peft_model
from transformers import LlamaConfig, LlamaForCausalLM

from lerobot_mobilevla.model.tokenizer import load_tiny_tokenizer

LORA_TARGETS = ["q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj"]


@pytest.fixture(scope="session")
def tokenizer():
    return load_tiny_tokenizer()


def _tiny_llama(tokenizer, seed: int = 0, initializer_range: float = 0.2) -> LlamaForCausalLM:
    """A 2-layer, 32-wide Llama over the tiny vocabulary (random init; a wide init so LoRA can steer it)."""
    torch.manual_seed(seed)
    config = LlamaConfig(
        vocab_size=len(tokenizer),
        hidden_size=32,
        intermediate_size=64,
        num_hidden_layers=2,
        num_attention_heads=2,
        num_key_value_heads=2,
        max_position_embeddings=256,
        initializer_range=initializer_range,
        pad_token_id=tokenizer.pad_token_id,
        bos_token_id=tokenizer.bos_token_id,
        eos_token_id=tokenizer.eos_token_id,
    )
    return LlamaForCausalLM(config)


def _with_lora(model, r: int = 8):
    return get_peft_model(model, LoraConfig(r=r, lora_alpha=2 * r, target_modules=LORA_TARGETS, task_type="CAUSAL_LM"))


@pytest.fixture
def tiny_llama(tokenizer):
    """`tiny_llama(seed=0, initializer_range=0.2)` -> a fresh tiny Llama over the tiny tokenizer."""
    return lambda seed=0, initializer_range=0.2: _tiny_llama(tokenizer, seed, initializer_range)


@pytest.fixture
def with_lora():
    """`with_lora(model, r=8)` -> the model wrapped by peft with LoRA on every projection."""
    return _with_lora

# The session fixtures this folder's tests share (imported here, not in each test module, where they would
# shadow the imported name: ruff's F811)
from grpo_stage_helpers import expert_dataset, sft_checkpoint  # noqa: E402, F401
