"""The shipped tiny tokenizer: special tokens, single-token tags, digit splitting, chat template, rebuild."""

from __future__ import annotations

import pytest

from lerobot_mobilevla.cot import format_completion
from lerobot_mobilevla.model.tokenizer import (
    ROLE_TOKENS,
    SPECIAL_TOKENS,
    TAG_TOKENS,
    TINY_TOKENIZER_DIR,
    TINY_VOCAB_SIZE,
    load_tiny_tokenizer,
    main,
)


def test_special_and_tag_tokens_are_single_tokens(tokenizer):
    assert [tokenizer.convert_tokens_to_ids(t) for t in SPECIAL_TOKENS] == list(range(len(SPECIAL_TOKENS)))
    assert (tokenizer.pad_token, tokenizer.bos_token, tokenizer.eos_token, tokenizer.unk_token) == SPECIAL_TOKENS[:4]
    for token in SPECIAL_TOKENS + TAG_TOKENS + ROLE_TOKENS:
        assert tokenizer(token, add_special_tokens=False).input_ids == [tokenizer.convert_tokens_to_ids(token)]
    assert 800 <= len(tokenizer) <= TINY_VOCAB_SIZE
    assert tokenizer.padding_side == "left"


def test_completion_round_trips_and_keeps_tags(tokenizer):
    text = format_completion("Obstacle at 1.25 m, so I steer right.", 0.45, -0.1, -1.37, "crawl")
    ids = tokenizer(text, add_special_tokens=False).input_ids
    assert tokenizer.decode(ids, skip_special_tokens=True) == text  # tags are not "special": they survive
    assert tokenizer.decode(tokenizer("<image><depth>x</s>").input_ids, skip_special_tokens=True) == "x"


def test_digits_are_split(tokenizer):
    tokens = tokenizer.convert_ids_to_tokens(tokenizer("[-1.375, 20]", add_special_tokens=False).input_ids)
    assert {"1", "3", "7", "5", "2", "0"} <= set(tokens)
    assert not any(sum(c.isdigit() for c in t) > 1 for t in tokens)


def test_chat_template(tokenizer):
    messages = [{"role": "user", "content": "go"}, {"role": "assistant", "content": "<think></think>"}]
    assert tokenizer.apply_chat_template(messages, tokenize=False) == "<s><|user|>\ngo\n<|assistant|>\n<think></think></s>"
    assert tokenizer.apply_chat_template(messages[:1], tokenize=False, add_generation_prompt=True).endswith(
        "<|user|>\ngo\n<|assistant|>\n")


def test_training_script_rebuilds_the_shipped_tokenizer(tmp_path):
    main(["--out", str(tmp_path)])  # the `python -m lerobot_mobilevla.model.tokenizer` entry point
    for name in ("tokenizer.json", "tokenizer_config.json", "chat_template.jinja"):
        assert (tmp_path / name).read_text() == (TINY_TOKENIZER_DIR / name).read_text(), name


def test_missing_tokenizer_dir_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="no tokenizer.json .*python -m lerobot_mobilevla.model.tokenizer"):
        load_tiny_tokenizer(tmp_path)
