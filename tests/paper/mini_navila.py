"""Miniature checkpoints in the exact on-disk layout of NaVILA (`a8cheng/navila-llama3-8b-8f`) and of Depth
Anything V2 Small, written offline with random weights (docs: NAVILA_CHECKPOINT.md sections 1-4):

    <root>/config.json          LlavaLlamaConfig: model_type llava_llama, llm_cfg / vision_tower_cfg /
                                mm_projector_cfg dicts, mm_vision_select_layer -2, cls_patch, 8 frames
    <root>/llm/                 LlamaForCausalLM (untied, bf16, sharded + index) + a Llama-3-style tokenizer
    <root>/vision_tower/        SiglipVisionModel, an odd 5x5 patch grid (70 px / 14) + preprocessor_config.json
    <root>/mm_projector/        mlp_downsample tensors layers.{1,2,4}.* + its config.json
    <depth>/                    DepthAnythingForDepthEstimation (backbone, neck, head), safetensors

The tokenizer is a byte-level BPE (tokenizers) with Llama-3's special tokens after the learnt vocabulary
(`<|begin_of_text|>`, `<|end_of_text|>`, `<|start_header_id|>`, `<|end_header_id|>`, `<|eot_id|>`, reserved ones),
EOS `<|eot_id|>`, no pad token, and the Llama-3 chat template; `len(tokenizer) == vocab_size` as in NaVILA.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

GRID_PATCHES = 5  # an odd grid: mlp_downsample pads it to 6x6 -> 9 tokens per frame
PATCH = 14
LLM_HIDDEN, VISION_HIDDEN = 64, 32
LLAMA3_SPECIALS = ("<|begin_of_text|>", "<|end_of_text|>", "<|reserved_special_token_0|>", "<|reserved_special_token_1|>",
                   "<|finetune_right_pad_id|>", "<|reserved_special_token_2|>", "<|start_header_id|>", "<|end_header_id|>",
                   "<|eom_id|>", "<|eot_id|>", "<|python_tag|>")
LLAMA3_CHAT_TEMPLATE = (
    "{% set loop_messages = messages %}{% for message in loop_messages %}{% set content = '<|start_header_id|>' + "
    "message['role'] + '<|end_header_id|>\n\n'+ message['content'] | trim + '<|eot_id|>' %}{% if loop.index0 == 0 %}"
    "{% set content = bos_token + content %}{% endif %}{{ content }}{% endfor %}{% if add_generation_prompt %}"
    "{{ '<|start_header_id|>assistant<|end_header_id|>\n\n' }}{% endif %}"
)


def _corpus() -> list[str]:
    from lerobot_mobilevla.model.tokenizer import training_corpus
    from lerobot_mobilevla.policy.prompt_recipes import NAVILA_SYSTEM, navila_question

    return training_corpus(n_samples=600) + [NAVILA_SYSTEM, navila_question("go to the red cube", ["", ""], "")] * 20


def write_tokenizer(directory: Path):
    """A Llama-3-style fast tokenizer into `directory` -> the `PreTrainedTokenizerFast`."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, processors, trainers
    from transformers import PreTrainedTokenizerFast

    raw = Tokenizer(models.BPE())
    raw.pre_tokenizer = pre_tokenizers.Sequence([pre_tokenizers.Digits(individual_digits=False),
                                                 pre_tokenizers.ByteLevel(add_prefix_space=False)])
    raw.decoder = decoders.ByteLevel()
    raw.train_from_iterator(_corpus(), trainers.BpeTrainer(vocab_size=700, initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
                                                           show_progress=False))
    raw.add_special_tokens(list(LLAMA3_SPECIALS))
    bos = raw.token_to_id("<|begin_of_text|>")
    raw.post_processor = processors.TemplateProcessing(single="<|begin_of_text|> $A", pair="<|begin_of_text|> $A $B:1",
                                                       special_tokens=[("<|begin_of_text|>", bos)])
    tok = PreTrainedTokenizerFast(tokenizer_object=raw, bos_token="<|begin_of_text|>", eos_token="<|eot_id|>",
                                  model_max_length=4096, padding_side="right")
    tok.chat_template = LLAMA3_CHAT_TEMPLATE
    tok.save_pretrained(str(directory), save_jinja_files=False)
    specials = {"bos_token": tok.bos_token, "eos_token": tok.eos_token}  # the 8B's file set (transformers 5 writes none)
    (directory / "special_tokens_map.json").write_text(json.dumps(specials, indent=2))
    return tok


def _bf16_save(module: torch.nn.Module, directory: Path, **kwargs) -> None:
    module.to(torch.bfloat16).save_pretrained(str(directory), **kwargs)


def write_mini_navila(root: Path, seed: int = 0) -> Path:
    """The miniature NaVILA checkpoint at `root` -> root."""
    from safetensors.torch import save_file
    from transformers import (
        LlamaConfig,
        LlamaForCausalLM,
        SiglipImageProcessor,
        SiglipVisionConfig,
        SiglipVisionModel,
    )

    torch.manual_seed(seed)
    root.mkdir(parents=True, exist_ok=True)
    tok = write_tokenizer(root / "llm")
    llm_config = LlamaConfig(
        vocab_size=len(tok), hidden_size=LLM_HIDDEN, intermediate_size=128, num_hidden_layers=2, num_attention_heads=4,
        num_key_value_heads=2, max_position_embeddings=2048, rope_theta=500000.0, rms_norm_eps=1e-5,
        tie_word_embeddings=False, bos_token_id=tok.bos_token_id, eos_token_id=tok.eos_token_id,
    )
    llm_config.tokenizer_model_max_length = 4096  # VILA's additions (llava/train/train.py)
    llm_config.tokenizer_padding_side = "right"
    _bf16_save(LlamaForCausalLM(llm_config), root / "llm", max_shard_size="100KB")  # sharded + index, as the 8B
    vision_config = SiglipVisionConfig(hidden_size=VISION_HIDDEN, intermediate_size=64, num_hidden_layers=3,
                                       num_attention_heads=2, image_size=GRID_PATCHES * PATCH, patch_size=PATCH)
    _bf16_save(SiglipVisionModel(vision_config), root / "vision_tower")
    SiglipImageProcessor(size={"height": vision_config.image_size, "width": vision_config.image_size}).save_pretrained(
        str(root / "vision_tower"))
    c4 = 4 * VISION_HIDDEN
    projector = {
        "layers.1.weight": 1 + 0.1 * torch.randn(c4), "layers.1.bias": 0.1 * torch.randn(c4),
        "layers.2.weight": torch.randn(LLM_HIDDEN, c4) / c4**0.5, "layers.2.bias": torch.zeros(LLM_HIDDEN),
        "layers.4.weight": torch.randn(LLM_HIDDEN, LLM_HIDDEN) / LLM_HIDDEN**0.5, "layers.4.bias": torch.zeros(LLM_HIDDEN),
    }
    (root / "mm_projector").mkdir(exist_ok=True)
    save_file({k: v.to(torch.bfloat16).contiguous() for k, v in projector.items()}, str(root / "mm_projector" / "model.safetensors"),
              metadata={"format": "pt"})
    projector_cfg = {"architectures": ["MultimodalProjector"], "mm_projector_type": "mlp_downsample",
                     "model_type": "v2l_projector", "torch_dtype": "bfloat16"}
    (root / "mm_projector" / "config.json").write_text(json.dumps(projector_cfg, indent=2))
    llm_cfg = json.loads((root / "llm" / "config.json").read_text())
    vision_cfg = json.loads((root / "vision_tower" / "config.json").read_text())
    top = {
        "architectures": ["LlavaLlamaModel"], "model_type": "llava_llama",
        "llm_cfg": llm_cfg, "vision_tower_cfg": vision_cfg, "mm_projector_cfg": projector_cfg,
        "mm_vision_select_layer": -2, "mm_vision_select_feature": "cls_patch", "image_aspect_ratio": "resize",
        "num_video_frames": 8, "fps": 0.0, "mm_use_im_start_end": False, "mm_use_im_patch_token": False,
        "hidden_size": LLM_HIDDEN, "mm_hidden_size": VISION_HIDDEN, "s2": False, "model_dtype": "torch.bfloat16",
        "time_token_ids": [], "resume_path": None, "tune_language_model": True, "tune_mm_projector": True,
        "tune_vision_tower": True,
    }
    (root / "config.json").write_text(json.dumps(top, indent=2))
    return root


def write_mini_depth_anything(root: Path, seed: int = 1) -> Path:
    """A miniature Depth Anything V2 (`DepthAnythingForDepthEstimation.save_pretrained`, safetensors) -> root."""
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config

    torch.manual_seed(seed)
    backbone = Dinov2Config(hidden_size=32, intermediate_size=64, num_hidden_layers=4, num_attention_heads=2, image_size=112,
                            patch_size=PATCH, out_features=["stage1", "stage2", "stage3", "stage4"], reshape_hidden_states=False)
    config = DepthAnythingConfig(backbone_config=backbone, patch_size=PATCH, neck_hidden_sizes=[8, 16, 32, 32],
                                 fusion_hidden_size=16, head_hidden_size=8, reassemble_hidden_size=32,
                                 depth_estimation_type="relative")
    DepthAnythingForDepthEstimation(config).save_pretrained(str(root))
    return root
