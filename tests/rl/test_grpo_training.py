"""GRPO runs on a tiny random-init Llama: a learnable reward rises, the reference stays frozen, and the
offline mode reads a real LeRobotDataset with the paper's three rewards."""

import contextlib
import json

import pytest
import torch

from lerobot_mobilevla.cot import DEFAULT_ACTIONS, action_label, build_user_prompt, format_completion
from lerobot_mobilevla.rewards import action_reward, format_reward, movement_reward
from lerobot_mobilevla.rl.grpo import (
    FramePromptSource,
    Groups,
    GRPOConfig,
    PromptBatch,
    Reference,
    freeze_all_but_adapters,
    text_prompt_batcher,
    train_grpo,
)
from lerobot_mobilevla.robots.sim_robot import ACTION_NAMES

SMALL_ID = 100  # ids below this are special tokens and single bytes: ~12% of the tiny vocabulary at random init


def small_id_reward(prompts, completions, completion_ids, **_):
    """A learnable toy reward: the share of completion tokens whose id is below SMALL_ID."""
    return [sum(i < SMALL_ID for i in ids) / max(len(ids), 1) for ids in completion_ids]


PROMPT_ROWS = [{"prompt": f"go to the {colour} cube"} for colour in ("red", "green", "blue", "yellow")]


def _source(tokenizer, rows=PROMPT_ROWS, samples_per_step=4):
    return FramePromptSource(rows, text_prompt_batcher(tokenizer), samples_per_step=samples_per_step, seed=0)


def _logits(model, tokenizer, adapter_disabled=False):
    enc = tokenizer([r["prompt"] for r in PROMPT_ROWS], padding=True, padding_side="left", return_tensors="pt")
    context = model.disable_adapter() if adapter_disabled else contextlib.nullcontext()
    with torch.no_grad(), context:
        return model(**enc).logits


def _mean(values):
    return sum(values) / len(values)


def test_lora_run_raises_a_learnable_reward_and_keeps_the_reference(tokenizer, tiny_llama, with_lora, tmp_path):
    base = tiny_llama()
    base_logits = _logits(base, tokenizer)
    base_state = {k: v.clone() for k, v in base.state_dict().items()}
    model = with_lora(base)
    saved = []
    cfg = GRPOConfig(
        num_generations=8, samples_per_step=4, max_steps=60, max_completion_length=8, learning_rate=2e-2,
        log_path=tmp_path / "grpo.jsonl", save_steps=20, progress=False, log_every=0,
    )
    history = train_grpo(model, tokenizer, _source(tokenizer), [small_id_reward], cfg, save_fn=saved.append)

    first, last = _mean([h["reward"] for h in history[:10]]), _mean([h["reward"] for h in history[-10:]])
    assert last > first + 0.2, (first, last)
    assert history[-1]["kl"] > 0  # the policy moved away from the reference...
    # ... while the reference (adapter disabled) is exactly the base model, whose weights did not change
    torch.testing.assert_close(_logits(model, tokenizer, adapter_disabled=True), base_logits)
    assert not torch.allclose(_logits(model, tokenizer), base_logits)
    for name, value in model.get_base_model().state_dict().items():
        key = name.replace(".base_layer", "")
        if "lora_" not in name:
            torch.testing.assert_close(value, base_state[key])

    assert saved == [20, 40, 60]
    lines = [json.loads(line) for line in (tmp_path / "grpo.jsonl").read_text().splitlines()]
    assert [line["step"] for line in lines] == list(range(1, 61))
    for key in ("rewards/small_id_reward", "reward", "reward_std", "kl", "clip_ratio", "completion_length",
                "frac_reward_zero_std", "loss", "grad_norm"):
        assert key in lines[-1]
    assert 1 <= lines[-1]["completion_length"] <= 8
    assert lines[0]["reward"] == pytest.approx(history[0]["reward"])


def test_full_model_reference_is_a_frozen_deep_copy(tokenizer, tiny_llama, with_lora, capsys):
    model = tiny_llama()
    before = _logits(model, tokenizer)
    reference = Reference(model)
    assert not reference.uses_adapter and not any(p.requires_grad for p in reference.frozen.parameters())
    cfg = GRPOConfig(num_generations=4, samples_per_step=2, max_steps=3, max_completion_length=6,
                     learning_rate=1e-2, progress=False, log_every=2)
    history = train_grpo(model, tokenizer, _source(tokenizer, samples_per_step=2), [small_id_reward], cfg)
    printed = capsys.readouterr().out.splitlines()
    assert len(printed) == 1 and printed[0].startswith("step=2 rewards/small_id_reward=") and " kl=" in printed[0]
    assert history[-1]["kl"] > 0
    assert not torch.allclose(_logits(model, tokenizer), before)
    torch.testing.assert_close(_logits(reference.frozen, tokenizer), before)


def test_adapter_reference_refuses_trainable_weights_outside_the_adapter(tokenizer, tiny_llama, with_lora):
    model = with_lora(tiny_llama())
    model.get_base_model().lm_head.weight.requires_grad_(True)
    with pytest.raises(ValueError, match="outside the adapter.*lm_head"):
        Reference(model)
    assert freeze_all_but_adapters(model) == ["base_model.model.lm_head.weight"]
    assert Reference(model).uses_adapter


def _final_lora_weights(tokenizer, tiny_llama, with_lora, **overrides):
    model = with_lora(tiny_llama())
    settings = {"num_generations": 4, "samples_per_step": 2, "max_steps": 2, "max_completion_length": 6, "learning_rate": 1e-2}
    cfg = GRPOConfig(**{**settings, **overrides}, progress=False, log_every=0)
    history = train_grpo(model, tokenizer, _source(tokenizer, samples_per_step=2), [small_id_reward], cfg)
    return {k: v.detach().clone() for k, v in model.named_parameters() if v.requires_grad}, history


def test_micro_batches_give_the_same_update(tokenizer, tiny_llama, with_lora):
    whole, _ = _final_lora_weights(tokenizer, tiny_llama, with_lora)
    micro, _ = _final_lora_weights(tokenizer, tiny_llama, with_lora, micro_batch_size=3)
    assert any(value.abs().sum() > 0 for name, value in whole.items() if "lora_B" in name)  # it did update
    for name in whole:
        torch.testing.assert_close(micro[name], whole[name], atol=1e-6, rtol=1e-5)


def _scripted_groups(tokenizer, completions_per_prompt):
    """A `generate_fn` (the online-mode hook) that returns fixed completions instead of sampling."""

    def generate_fn(model, tok, batch: PromptBatch, cfg):
        n = cfg.num_generations
        texts = [c for _ in batch.prompts for c in completions_per_prompt]
        enc = tok([t + tok.eos_token for t in texts], padding=True, padding_side="right", return_tensors="pt")
        ids = batch.model_inputs["input_ids"].repeat_interleave(n, dim=0)
        mask = batch.model_inputs["attention_mask"].repeat_interleave(n, dim=0)
        columns = {k: [v for v in vals for _ in range(n)] for k, vals in batch.reward_columns.items()}
        prompts = [p for p in batch.prompts for _ in range(n)]
        return Groups(ids, mask, enc["input_ids"], enc["attention_mask"], {}, prompts, texts, columns)

    return generate_fn


def _tiny_lerobot_dataset(root):
    """2 episodes x 3 frames, float features only: state, action [vx, vy, wz, action_id], task."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {
        "observation.state": {"dtype": "float32", "shape": (5,), "names": ["vx", "vy", "wz", "body_height", "carrying"]},
        "action": {"dtype": "float32", "shape": (4,), "names": list(ACTION_NAMES)},
    }
    dataset = LeRobotDataset.create("local/grpo_tiny", fps=10, features=features, root=root, use_videos=False)
    for task, action in (("go to the red cube", [0.5, 0.0, 0.0, 0.0]), ("crawl under the bar", [0.3, 0.0, 0.0, 2.0])):
        for _ in range(3):
            dataset.add_frame({"observation.state": torch.zeros(5), "action": torch.tensor(action), "task": task})
        dataset.save_episode()
    dataset.finalize()
    return LeRobotDataset("local/grpo_tiny", root=root)


def test_offline_mode_on_a_lerobot_dataset_with_the_paper_rewards(tokenizer, tiny_llama, with_lora, tmp_path):
    dataset = _tiny_lerobot_dataset(tmp_path / "ds")
    text_batch = text_prompt_batcher(tokenizer)

    def frames_to_batch(frames):  # what the policy wrapper provides (text-only here)
        rows = []
        for frame in frames:
            chat = [{"role": "user", "content": build_user_prompt(frame["task"])}]
            prompt = tokenizer.apply_chat_template(chat, tokenize=False, add_generation_prompt=True)
            rows.append({"prompt": prompt, "velocity": frame["action"][:3].tolist(),
                         "action": action_label(frame["action"][3].item())})
        return text_batch(rows)

    source = FramePromptSource(dataset, frames_to_batch, samples_per_step=2, seed=0)
    batch = next(iter(source))
    assert batch.model_inputs["input_ids"].shape[0] == 2 and batch.reward_columns["action"][0] in DEFAULT_ACTIONS

    # sampled responses from the random model: every reward column is present and in range
    cfg = GRPOConfig(num_generations=4, samples_per_step=2, max_steps=2, max_completion_length=12,
                     learning_rate=1e-3, progress=False, log_every=0)
    rewards = [movement_reward, action_reward, format_reward]
    history = train_grpo(with_lora(tiny_llama()), tokenizer, source, rewards, cfg)
    for name in ("movement_reward", "action_reward", "format_reward"):
        assert -1.0 <= history[-1][f"rewards/{name}"] <= 1.0

    # scripted responses through the generate_fn hook: the format reward is switched off (logged, not summed)
    forward, crawl = format_completion("ahead", 0.5, 0.0, 0.0, "move"), format_completion("low", 0.3, 0.0, 0.0, "crawl")
    scripted = [forward, crawl, "<think>??</think>", format_completion("turn", 0.0, 0.0, 1.0, "move")]
    cfg = GRPOConfig(num_generations=4, samples_per_step=2, max_steps=1, max_completion_length=64,
                     reward_switches=[True, True, False], progress=False, log_every=0)
    history = train_grpo(with_lora(tiny_llama()), tokenizer, source, rewards, cfg,
                         generate_fn=_scripted_groups(tokenizer, scripted))
    record = history[0]
    assert record["rewards/movement_reward"] == pytest.approx(2 / 4)  # both ground truths go forward: cosine 1, 1, 0, 0
    assert record["rewards/format_reward"] == pytest.approx(3 / 4)  # logged although switched off
    assert record["reward"] == pytest.approx(record["rewards/movement_reward"] + record["rewards/action_reward"])
    assert record["frac_reward_zero_std"] == 0.0
