"""MobileVLAModel: placeholders, loss masking, generation, GRPO's log-probs on it, LoRA (checkpoints: tests/policy)."""

from __future__ import annotations

import json

import pytest
import torch
from model_test_inputs import FRAMES, encode_prompts, modality_inputs

from lerobot_mobilevla.model import LoraSettings, MobileVLAModel, MobileVLAModelConfig, apply_lora, paper
from lerobot_mobilevla.model.vla import positions_from_mask

INSTRUCTIONS = ["go to the red cube", "crawl under the bar quickly and then stop next to the sofa"]


def _inputs(tokenizer, cfg, instructions=INSTRUCTIONS, seed=0):
    return {**encode_prompts(tokenizer, cfg, instructions), **modality_inputs(cfg, len(instructions), seed)}


def _perturb_lora(model, seed=1):
    """LoRA B matrices start at zero; give them values so the adapter changes the output."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if "lora_B" in name:
                p.copy_(torch.randn(p.shape, generator=g) * 0.5)


def test_config_json_round_trip(cfg):
    data = json.loads(json.dumps(cfg.to_dict()))
    assert data == cfg.to_dict() and MobileVLAModelConfig.from_dict(data).to_dict() == data
    with pytest.raises(ValueError, match="unknown keys"):
        MobileVLAModelConfig.from_dict({**data, "bogus": 1})
    with pytest.raises(ValueError, match="tokens_per_image must be a positive perfect square"):
        MobileVLAModelConfig.from_dict({**data, "tokens_per_image": 5})


def test_presets(model, cfg, tokenizer):
    assert 0.5e6 < model.num_parameters() < 5e6
    assert cfg.llm["vocab_size"] == len(tokenizer) and "lora" not in cfg.to_dict() and "num_frames" not in cfg.to_dict()
    assert (cfg.image_token_id, cfg.depth_token_id, cfg.points_token_id) == tuple(
        tokenizer.convert_tokens_to_ids(t) for t in ("<image>", "<depth>", "<points>"))
    big = paper()
    assert (LoraSettings().r, LoraSettings().alpha, LoraSettings().dropout, LoraSettings().target_modules) == (
        16, 32, 0.05, ("q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj"))  # the paper's LoRA
    assert big.pretrained == {"navila": "a8cheng/navila-llama3-8b-8f", "depth": "depth-anything/Depth-Anything-V2-Small-hf"}
    assert (big.projector_type, big.tokens_per_image) == ("mlp_downsample", 196)  # 27x27 SigLIP grid, 2x2-merged
    assert big.llm["hidden_size"] == 4096


@pytest.mark.parametrize("modality", ["image", "depth", "points"])
def test_placeholder_count_mismatch_names_the_modality(model, tokenizer, cfg, modality):
    inputs = _inputs(tokenizer, cfg)
    token_id = {"image": cfg.image_token_id, "depth": cfg.depth_token_id, "points": cfg.points_token_id}[modality]
    ids = inputs["input_ids"].clone()
    first = (ids[1] == token_id).nonzero()[0, 0]
    ids[1, first] = tokenizer.convert_tokens_to_ids("Ġthe")  # one placeholder fewer in row 1
    with pytest.raises(ValueError, match=rf"^{modality}: each row of input_ids must hold \d+ <{modality}> placeholders"):
        model(**{**inputs, "input_ids": ids})


def test_missing_modality_tensor_is_an_error(model, tokenizer, cfg):
    inputs = _inputs(tokenizer, cfg)
    inputs["depth_values"] = None
    with pytest.raises(ValueError, match="depth: input_ids hold <depth> placeholders .* no depth_values"):
        model(**inputs)


def test_features_land_on_placeholders(model, tokenizer, cfg):
    """Changing the depth map changes the outputs; the text-only prefix before the placeholders does not."""
    inputs = _inputs(tokenizer, cfg)
    base = model(**inputs).logits
    other = model(**{**inputs, "depth_values": inputs["depth_values"] + 1.0}).logits
    first_depth = (inputs["input_ids"][0] == cfg.depth_token_id).nonzero()[0, 0]
    torch.testing.assert_close(base[0, :first_depth], other[0, :first_depth])
    assert not torch.allclose(base[0, first_depth:], other[0, first_depth:])


def test_loss_is_cross_entropy_on_label_positions_only(model, tokenizer, cfg):
    inputs = _inputs(tokenizer, cfg)
    ids = inputs["input_ids"]
    labels = torch.full_like(ids, -100)
    labels[:, -5:] = ids[:, -5:]
    out = model(**inputs, labels=labels)
    logits = out.logits[:, :-1].reshape(-1, out.logits.shape[-1])
    manual = torch.nn.functional.cross_entropy(logits, labels[:, 1:].reshape(-1), ignore_index=-100)
    torch.testing.assert_close(out.loss, manual)
    # tokens outside the labels do not enter the loss directly: changing a masked label changes nothing
    labels_elsewhere = labels.clone()
    labels_elsewhere[:, 3] = -100
    torch.testing.assert_close(model(**inputs, labels=labels_elsewhere).loss, out.loss)
    with pytest.raises(ValueError, match="labels shape"):
        model(**inputs, labels=labels[:, 1:])


def test_generate_with_and_without_cache_agree(model, tokenizer, cfg):
    inputs = _inputs(tokenizer, cfg)
    cached = model.generate(**inputs, max_new_tokens=24, use_cache=True)
    uncached = model.generate(**inputs, max_new_tokens=24, use_cache=False)
    assert torch.equal(cached, uncached)
    prompt_len = inputs["input_ids"].shape[1]
    assert torch.equal(cached[:, :prompt_len], inputs["input_ids"])  # the prompt is included
    assert cached.shape[1] <= prompt_len + 24


def test_left_padding_does_not_change_greedy_tokens(model, tokenizer, cfg):
    inputs = _inputs(tokenizer, cfg)
    batch = model.generate(**inputs, max_new_tokens=16)
    single = _inputs(tokenizer, cfg, INSTRUCTIONS[:1])
    single = {k: v[:1] if k.endswith("values") else v for k, v in single.items()}
    alone = model.generate(**single, max_new_tokens=16)
    pl_batch, pl_alone = inputs["input_ids"].shape[1], single["input_ids"].shape[1]
    n = min(batch.shape[1] - pl_batch, alone.shape[1] - pl_alone)
    assert torch.equal(batch[0, pl_batch : pl_batch + n], alone[0, pl_alone : pl_alone + n])
    right_padded = {**inputs, "attention_mask": inputs["attention_mask"].flip(1)}
    with pytest.raises(ValueError, match="left-padded"):
        model.generate(**right_padded, max_new_tokens=2)


def test_sampling_groups_shape_and_reproducibility(model, tokenizer, cfg):
    inputs = _inputs(tokenizer, cfg)
    kwargs = {"max_new_tokens": 12, "do_sample": True, "temperature": 0.9, "top_p": 0.95, "top_k": 50, "num_return_sequences": 3}
    a = model.generate(**inputs, generator=torch.Generator().manual_seed(3), **kwargs)
    b = model.generate(**inputs, generator=torch.Generator().manual_seed(3), **kwargs)
    assert a.shape[0] == 2 * 3 and torch.equal(a, b)
    prompt_len = inputs["input_ids"].shape[1]
    assert torch.equal(a[:3, :prompt_len], inputs["input_ids"][:1].expand(3, -1))
    assert len({tuple(row) for row in a[:3, prompt_len:].tolist()}) > 1  # random init: samples differ


def test_generate_stops_at_eos_and_pads(model, tokenizer, cfg):
    inputs = _inputs(tokenizer, cfg)
    first = model.generate(**inputs, max_new_tokens=1)[:, -1]
    out = model.generate(**inputs, max_new_tokens=8, eos_token_id=int(first[0]))
    prompt_len = inputs["input_ids"].shape[1]
    assert out[0, prompt_len] == first[0]
    assert (out[0, prompt_len + 1 :] == cfg.pad_token_id).all()


def test_grpo_token_logps_on_the_model_match_a_manual_gather_per_row(model, tokenizer, cfg):
    """GRPO's log-probs (`grpo.token_logps`, the one home) on this model: B*n rows of prompt + completion, the
    LM head on the last C + 1 positions only, equal to each row's own forward pass, log-softmax and gather."""
    from lerobot_mobilevla.rl.grpo import token_logps

    inputs = _inputs(tokenizer, cfg)
    n = 2
    gen = model.generate(**inputs, max_new_tokens=6, do_sample=True, num_return_sequences=n,
                         generator=torch.Generator().manual_seed(0))
    prompt_len = inputs["input_ids"].shape[1]
    completion = gen[:, prompt_len:]
    mask = torch.ones_like(completion)
    mask[1, 4:] = 0  # a shorter completion, right-padded
    extras = {k: v.repeat_interleave(n, dim=0) for k, v in modality_inputs(cfg, 2).items()}
    attention = torch.cat([inputs["attention_mask"].repeat_interleave(n, dim=0), mask], dim=1)
    logprobs = token_logps(model, gen, attention, extras, completion.shape[1], 0.7, logits_to_keep=True)
    assert logprobs.shape == completion.shape
    for row in range(completion.shape[0]):
        p = row // n
        length = int(mask[row].sum())
        full_ids = torch.cat([inputs["input_ids"][p], completion[row, :length]])[None]
        full_mask = torch.cat([inputs["attention_mask"][p], mask[row, :length]])[None]
        single = {k: v[p : p + 1] for k, v in modality_inputs(cfg, 2).items()}
        logits = model(input_ids=full_ids, attention_mask=full_mask, **single).logits[0]
        manual = torch.log_softmax(logits[prompt_len - 1 : prompt_len - 1 + length] / 0.7, dim=-1)
        manual = manual.gather(-1, completion[row, :length, None]).squeeze(-1)
        torch.testing.assert_close(logprobs[row, :length], manual, atol=1e-4, rtol=1e-4)


def test_lora_trains_only_adapters_in_the_llm(model):
    apply_lora(model, LoraSettings())
    trainable = {name for name, p in model.named_parameters() if p.requires_grad}
    llm_trainable = {n for n in trainable if n.startswith("llm.")}
    assert llm_trainable and all("lora_" in n for n in llm_trainable)
    targets = {"q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj"}
    assert {n.split(".lora_")[0].split(".")[-1] for n in llm_trainable} == targets
    assert not any(n.startswith(("vision_tower.", "depth_tower.")) for n in trainable)
    assert {n.split(".")[0] for n in trainable} == {"llm", "mm_projector", "depth_projector", "point_projector", "point_encoder"}
    r = model.llm.peft_config["default"].r
    assert r == 16 and model.llm.peft_config["default"].lora_alpha == 32
    model.train()
    assert not model.vision_tower.training and not model.depth_tower.training and model.point_encoder.training


def test_disable_adapter_gives_base_logits(model, tokenizer, cfg):
    inputs = _inputs(tokenizer, cfg)
    with pytest.raises(RuntimeError, match="apply_lora"), model.disable_adapter():
        pass
    base = model(**inputs).logits
    apply_lora(model, LoraSettings())
    _perturb_lora(model)
    adapted = model(**inputs).logits
    assert not torch.allclose(adapted, base)
    with model.disable_adapter():
        torch.testing.assert_close(model(**inputs).logits, base)
    torch.testing.assert_close(model(**inputs).logits, adapted)


def test_positions_from_mask():
    mask = torch.tensor([[0, 0, 1, 1, 1], [1, 1, 1, 1, 1]])
    assert positions_from_mask(mask).tolist() == [[0, 0, 0, 1, 2], [0, 1, 2, 3, 4]]


def test_bfloat16_model_runs(model, tokenizer, cfg):
    """The dtype the paper preset loads the 8B model in (`from_navila(dtype=torch.bfloat16)`)."""
    model.to(torch.bfloat16)
    inputs = _inputs(tokenizer, cfg)
    logits = model(**inputs).logits
    assert logits.dtype == torch.bfloat16 and torch.isfinite(logits.float()).all()
    out = model.generate(**inputs, max_new_tokens=4)
    assert out.shape[0] == 2


def test_non_finite_pixels_are_rejected(model, tokenizer, cfg):
    inputs = _inputs(tokenizer, cfg)
    inputs["pixel_values"][0, 0, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="pixel_values contains NaN"):
        model(**inputs)


def test_adopt_tokenizer_extends_a_tokenizer_without_vla_tokens(tokenizer, tmp_path):
    """The paper path: a pretrained tokenizer lacking placeholders / tags / pad gets them, the LLM grows."""
    from tokenizers import Tokenizer, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    from lerobot_mobilevla.model import tiny

    raw = Tokenizer(models.BPE(unk_token="<unk>"))
    raw.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    raw.train_from_iterator(["go to the red cube", "turn left at the sofa"] * 20,
                            trainers.BpeTrainer(vocab_size=300, special_tokens=["<|begin|>", "<|end|>", "<unk>"],
                                                initial_alphabet=pre_tokenizers.ByteLevel.alphabet(), show_progress=False))
    plain = PreTrainedTokenizerFast(tokenizer_object=raw, bos_token="<|begin|>", eos_token="<|end|>", unk_token="<unk>")
    cfg = tiny()
    cfg.llm["vocab_size"] = len(plain)
    torch.manual_seed(0)
    model = MobileVLAModel(cfg)
    model.adopt_tokenizer(plain)
    for token in ("<image>", "<depth>", "<points>", "<pad>", "<think>", "</answer>"):
        assert len(plain(token, add_special_tokens=False).input_ids) == 1, token
    assert model.config.llm["vocab_size"] == len(plain) == model.llm.get_input_embeddings().num_embeddings
    assert model.config.image_token_id == plain.convert_tokens_to_ids("<image>")
    assert model.config.eos_token_id == plain.eos_token_id and model.config.pad_token_id == plain.pad_token_id
    counts = model.config.placeholder_counts(FRAMES)
    text = "<image>" * counts["image"] + "<depth>" * counts["depth"] + "<points>" * counts["points"] + "go"
    enc = plain([text], return_tensors="pt")
    logits = model(input_ids=enc.input_ids, attention_mask=enc.attention_mask, **modality_inputs(model.config, 1)).logits
    assert logits.shape[-1] == len(plain)
    rebuilt = MobileVLAModel(MobileVLAModelConfig.from_dict(json.loads(json.dumps(model.config.to_dict()))))
    rebuilt.load_state_dict(model.state_dict())


def test_construction_is_deterministic_under_a_seed(cfg):
    torch.manual_seed(7)
    a = MobileVLAModel(cfg).state_dict()
    torch.manual_seed(7)
    b = MobileVLAModel(cfg).state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_adopt_tokenizer_is_a_no_op_for_the_tiny_preset(model, cfg):
    from lerobot_mobilevla.model import load_tiny_tokenizer

    tok = load_tiny_tokenizer()
    before = (len(tok), cfg.to_dict())
    model.adopt_tokenizer(tok)
    assert (len(tok), model.config.to_dict()) == before
