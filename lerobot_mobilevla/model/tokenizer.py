"""The tiny preset's tokenizer: a byte-level BPE trained with `tokenizers` on template text.

The shipped files live in `lerobot_mobilevla/model/tiny_tokenizer/` and load offline with
`load_tiny_tokenizer()` (= `PreTrainedTokenizerFast.from_pretrained(TINY_TOKENIZER_DIR)`).
Rebuild them (deterministic) with

    python -m lerobot_mobilevla.model.tokenizer --out lerobot_mobilevla/model/tiny_tokenizer

Design:
- byte-level BPE (every string encodes, nothing is `<unk>` in practice, decode round-trips exactly),
  digits split one per token so numbers such as `-0.35` tokenise the same way in every context;
- special tokens with fixed ids 0..6 (`SPECIAL_TOKENS` order): `<pad> <s> </s> <unk> <image> <depth>
  <points>`; they are dropped by `decode(..., skip_special_tokens=True)`;
- the CoT tags `<think> </think> <answer> </answer>` and the chat role markers `<|system|> <|user|>
  <|assistant|>` are single added tokens that are *not* special, so they survive decoding;
- chat template: `<s>` then per turn `<|role|>\\n{content}` followed by `</s>` for assistant turns and
  `\\n` otherwise; `add_generation_prompt=True` appends `<|assistant|>\\n`.
"""

from __future__ import annotations

import itertools
import random
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from transformers import PreTrainedTokenizerFast

from lerobot_mobilevla.cli import docstring_parser

from ..cot import DEFAULT_ACTIONS, build_user_prompt, format_completion

TINY_TOKENIZER_DIR = Path(__file__).with_name("tiny_tokenizer")

PAD, BOS, EOS, UNK = "<pad>", "<s>", "</s>", "<unk>"
IMAGE_TOKEN, DEPTH_TOKEN, POINTS_TOKEN = "<image>", "<depth>", "<points>"
SPECIAL_TOKENS = (PAD, BOS, EOS, UNK, IMAGE_TOKEN, DEPTH_TOKEN, POINTS_TOKEN)
"""Special tokens; their ids are their index here (0..6) in the tiny tokenizer."""
TAG_TOKENS = ("<think>", "</think>", "<answer>", "</answer>")
ROLE_TOKENS = ("<|system|>", "<|user|>", "<|assistant|>")

TINY_VOCAB_SIZE = 1024
"""Upper bound for the BPE vocabulary (the template corpus yields ~830 tokens; the tiny LLM uses len(tokenizer))."""

CHAT_TEMPLATE = (
    "{{ bos_token }}"
    "{% for message in messages %}"
    "{{ '<|' + message['role'] + '|>\n' + message['content'] }}"
    "{% if message['role'] == 'assistant' %}{{ eos_token }}{% else %}{{ '\n' }}{% endif %}"
    "{% endfor %}"
    "{% if add_generation_prompt %}{{ '<|assistant|>\n' }}{% endif %}"
)

_COLOURS = ("red", "green", "blue", "yellow", "white", "black", "orange", "purple")
_OBJECTS = (
    "cube", "ball", "sofa", "chair", "table", "door", "box", "cone", "traybox", "plant", "bed", "couch",
    "painting", "window", "staircase", "railing", "fireplace", "sink", "counter", "refrigerator", "rug",
    "mirror", "lamp", "shelf", "bookcase", "desk", "television", "cabinet", "archway", "pillar", "bench",
    "toilet", "shower", "bathtub", "wardrobe", "piano", "stool", "vase", "curtain", "doorway", "island",
)
_SPEEDS = ("slowly", "normally", "quickly", "")
_GAITS = ("trotting", "pronking", "pacing", "bounding", "")
_ROOMS = (
    "kitchen", "bedroom", "hallway", "living room", "bathroom", "stairs", "office", "dining room", "lobby",
    "corridor", "garage", "balcony", "patio", "laundry room", "closet", "foyer", "entrance", "library",
)
_VERBS = (
    "walk", "go", "turn left", "turn right", "exit", "enter", "continue", "head", "move forward",
    "walk straight", "go down", "go up", "climb", "pass", "follow", "make a left", "make a right", "wait",
)


def _quard_instructions(rng: random.Random) -> Iterator[str]:
    """QUARD-style task instructions (go to / go avoid / go through / crawl / distinguish / unload)."""
    while True:
        colour, obj = rng.choice(_COLOURS), rng.choice(_OBJECTS)
        speed, gait = rng.choice(_SPEEDS), rng.choice(_GAITS)
        base = rng.choice(
            (
                f"go to the {colour} {obj}",
                f"go to the {obj} and avoid the obstacle",
                f"go through the {colour} rectangle tunnel",
                "crawl under the bar",
                f"distinguish letter {rng.choice('abcdefghijklmnopqrstuvwxyz')}",
                f"unload the ball into the {colour} traybox",
            )
        )
        yield " ".join(part for part in (base, speed, f"with {gait} gait" if gait else "") if part)


def _r2r_instructions(rng: random.Random) -> Iterator[str]:
    """R2R-style multi-step navigation instructions."""
    while True:
        steps = [
            f"{rng.choice(_VERBS)} {rng.choice(('into', 'past', 'through', 'towards', 'out of', 'around', 'along', 'between', 'beside'))} the "
            f"{rng.choice(_ROOMS + _OBJECTS)}"
            for _ in range(rng.randint(2, 4))
        ]
        text = ", ".join(steps) + f" and stop {rng.choice(('next to', 'in front of', 'near'))} the {rng.choice(_OBJECTS)}."
        yield text[0].upper() + text[1:]


def _completion(rng: random.Random, instruction: str) -> str:
    """A canonical completion (`cot.format_completion`) with a random command for `instruction`."""
    vx = round(rng.uniform(-1.0, 1.0), 2)
    vy = round(rng.uniform(-0.5, 0.5), 2)
    wz = round(rng.uniform(-1.5, 1.5), 2)
    action = rng.choice(DEFAULT_ACTIONS)
    think = rng.choice(
        (
            f"The instruction is to {instruction.lower().rstrip('.')}. The target is ahead, so I move forward.",
            "I see the goal on the left of the image; I turn left while walking forward.",
            "The depth map shows an obstacle 1.5 metres ahead, so I slow down and steer right.",
            "The bar is low, so I lower my body and crawl forward.",
            "I have reached the target, so I stop.",
            f"Step {rng.randint(1, 30)}: the {rng.choice(_OBJECTS)} is {rng.randint(1, 9)} m away at "
            f"{rng.randint(0, 90)} degrees.",
            "",
        )
    )
    return format_completion(think, vx, vy, wz, action)


def training_corpus(n_samples: int = 6000, seed: int = 0) -> list[str]:
    """Template text for BPE training: user prompts (`cot.build_user_prompt`) over QUARD and R2R
    instructions, and canonical CoT completions."""
    rng = random.Random(seed)
    quard, r2r = _quard_instructions(rng), _r2r_instructions(rng)
    texts: list[str] = []
    for source in itertools.islice(itertools.cycle((quard, r2r)), n_samples):
        instruction = next(source)
        texts.append(build_user_prompt(instruction, DEFAULT_ACTIONS))
        texts.append(_completion(rng, instruction))
    return texts


def train_tiny_tokenizer(vocab_size: int = TINY_VOCAB_SIZE, n_samples: int = 6000, seed: int = 0) -> PreTrainedTokenizerFast:
    """Train the byte-level BPE on `training_corpus(...)` and wrap it as a `PreTrainedTokenizerFast`."""
    from tokenizers import (
        AddedToken,
        Tokenizer,
        decoders,
        models,
        pre_tokenizers,
        trainers,
    )

    tok = Tokenizer(models.BPE(unk_token=UNK))
    tok.pre_tokenizer = pre_tokenizers.Sequence(
        [pre_tokenizers.Digits(individual_digits=True), pre_tokenizers.ByteLevel(add_prefix_space=False)]
    )
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size,
        special_tokens=list(SPECIAL_TOKENS),
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    tok.train_from_iterator(training_corpus(n_samples, seed), trainer=trainer)
    tok.add_tokens([AddedToken(t, special=False, normalized=False) for t in TAG_TOKENS + ROLE_TOKENS])
    fast = PreTrainedTokenizerFast(
        tokenizer_object=tok,
        pad_token=PAD,
        bos_token=BOS,
        eos_token=EOS,
        unk_token=UNK,
        extra_special_tokens={"image_token": IMAGE_TOKEN, "depth_token": DEPTH_TOKEN, "points_token": POINTS_TOKEN},
        padding_side="left",
        model_max_length=4096,
    )
    fast.chat_template = CHAT_TEMPLATE
    return fast


def load_tiny_tokenizer(path: str | Path = TINY_TOKENIZER_DIR) -> PreTrainedTokenizerFast:
    """Load the shipped (or a rebuilt) tiny tokenizer offline; left padding (for generation)."""
    path = Path(path)
    if not (path / "tokenizer.json").is_file():
        raise FileNotFoundError(
            f"no tokenizer.json in {path}: rebuild it with `python -m lerobot_mobilevla.model.tokenizer --out {path}`"
        )
    tok = PreTrainedTokenizerFast.from_pretrained(str(path), local_files_only=True)
    for i, name in enumerate(SPECIAL_TOKENS):
        if tok.convert_tokens_to_ids(name) != i:
            raise ValueError(f"{path}: special token {name!r} must have id {i}, got {tok.convert_tokens_to_ids(name)}")
    return tok


def encode_texts(tokenizer, texts: Sequence[str]) -> list[list[int]]:
    """Texts -> token ids, no special token added (a chat-formatted prompt has its own; a CoT target gets EOS
    appended by the caller): the one tokenisation rule of prompts and targets in the policy and GRPO."""
    return tokenizer(list(texts), add_special_tokens=False)["input_ids"]


def encode_prompts(tokenizer, texts: Sequence[str], device: Any = None) -> tuple[Any, Any]:
    """Chat-formatted prompt texts -> `(input_ids, attention_mask)`, each `(B, P)` long, LEFT-padded with the
    tokenizer's pad token (every prompt ends at column P - 1, where generation and the CoT target start):
    `encode_texts`' ids, padded. The one prompt batch of the policy (training and `select_action`) and GRPO."""
    encoded = tokenizer(list(texts), padding=True, padding_side="left", add_special_tokens=False, return_tensors="pt")
    ids, mask = encoded["input_ids"], encoded["attention_mask"]
    return (ids, mask) if device is None else (ids.to(device), mask.to(device))


def decode_completions(tokenizer, completion_ids, completion_mask=None) -> list[str]:
    """Completion token ids (B, C) -> texts, the one decoding rule of the policy and GRPO: positions where
    `completion_mask` is 0 (after EOS) are dropped, then every special token (pad, BOS, EOS, Llama-3's
    `<|eot_id|>`, the modality placeholders) is skipped; the CoT tags are plain added tokens and stay."""
    if completion_mask is not None:
        pad = tokenizer.pad_token_id if tokenizer.pad_token_id is not None else tokenizer.eos_token_id
        completion_ids = completion_ids.masked_fill(completion_mask == 0, pad)
    return tokenizer.batch_decode(completion_ids.tolist(), skip_special_tokens=True)


def fit_target_ids(ids: list[int], budget: int, think_close_id: int | None) -> list[int]:
    """A CoT target's token ids cut to at most `budget`, never losing the answer: an over-long target is cut
    inside its reasoning and keeps `</think><answer>...</answer>` (from `think_close_id` on). Only a target
    whose answer alone exceeds the budget (or that has no `</think>`) is cut from the end."""
    if len(ids) <= budget:
        return ids
    if think_close_id is not None and think_close_id in ids:
        tail = ids[ids.index(think_close_id):]
        if len(tail) < budget:
            return ids[: budget - len(tail)] + tail
    return ids[:budget]


def main(argv: list[str] | None = None) -> None:
    parser = docstring_parser(__doc__)
    parser.add_argument("--out", type=Path, default=TINY_TOKENIZER_DIR, help="output directory")
    parser.add_argument("--vocab-size", type=int, default=TINY_VOCAB_SIZE)
    parser.add_argument("--samples", type=int, default=6000, help="instructions in the training corpus")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    tok = train_tiny_tokenizer(args.vocab_size, args.samples, args.seed)
    args.out.mkdir(parents=True, exist_ok=True)
    tok.save_pretrained(str(args.out))
    print(f"wrote {len(tok)} tokens to {args.out}")


if __name__ == "__main__":
    main()
