"""The prompt recipes of `mobilevla_r1`: which text and which past frames the model sees.

- "mobilevla" (the tiny presets): modality placeholders, then the CoT contract's user prompt
  (`cot.build_user_prompt`) in the tokenizer's chat template; frames every `frame_stride` control steps.
- "navila" (the paper preset): NaVILA's navigation question and its llama_3 conversation, verbatim
  (docs: NAVILA_CHECKPOINT.md section 8), so a NaVILA checkpoint reads what it was trained on; our depth and
  point placeholders and the CoT contract's output format follow its question. Frames are NaVILA's:
  `num_frames - 1` spread evenly over the episode so far (`navila_frame_indices`) plus the current one.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from lerobot_mobilevla import cot

PROMPT_RECIPES = ("mobilevla", "navila")

NAVILA_SYSTEM = (
    "You are a helpful language and vision assistant. You are able to understand the visual content that the user "
    "provides, and assist the user with a variety of tasks using natural language."
)


def navila_frame_indices(length: int, num_frames: int) -> list[int]:
    """NaVILA's frame sampling over an episode's `length` frames so far (the current one last) -> `num_frames`
    indices into them, oldest first; -1 = a black frame (fewer frames than `num_frames`: NaVILA puts black
    frames in front). `np.linspace(0, L-1, num_frames-1, endpoint=False)` over the padded list, then its last."""
    if length < 1 or num_frames < 1:
        raise ValueError(f"navila_frame_indices: expected length >= 1 and num_frames >= 1, got {length}, {num_frames}")
    pad = max(0, num_frames - length)
    padded = max(length, num_frames)
    picks = np.linspace(0, padded - 1, num=num_frames - 1, endpoint=False, dtype=int).tolist() + [padded - 1]
    return [p - pad for p in picks]  # negative = one of the black frames in front


def navila_question(instruction: str, image_blocks: Sequence[str], tail: str) -> str:
    """NaVILA's user turn: the history frames' blocks, the current frame's block, the task; `tail` follows."""
    history, current = image_blocks[:-1], image_blocks[-1]
    return (
        "Imagine you are a robot programmed for navigation tasks. You have been given a video of historical "
        "observations " + "".join(f"{block}\n" for block in history) + f", and current observation {current}\n. "
        f'Your assigned task is: "{instruction}" Analyze this series of images to decide your next action, which '
        "could be turning left or right by a specific degree, moving forward a certain distance, or stop if the "
        "task is completed." + tail
    )


def navila_conversation(question: str) -> str:
    """NaVILA's llama_3 conversation up to the assistant's turn (its `conv_llama_3`, system message included)."""
    return (
        f"<|begin_of_text|><|start_header_id|>system<|end_header_id|>\n\n{NAVILA_SYSTEM}<|eot_id|>"
        f"<|start_header_id|>user<|end_header_id|>\n\n{question}<|eot_id|>"
        "<|start_header_id|>assistant<|end_header_id|>\n\n"
    )


def prompt_text(recipe: str, tokenizer, instruction: str, counts: dict[str, int], num_frames: int,
                use_depth: bool, use_points: bool, actions: Sequence[str]) -> str:
    """The chat-formatted prompt of `recipe` with `counts` placeholders per modality (`placeholder_counts`)."""
    depth = "<depth>" * counts["depth"] if use_depth else ""
    points = "<points>" * counts["points"] if use_points else ""
    if recipe == "mobilevla":
        user = "<image>" * counts["image"] + depth + points + "\n" + cot.build_user_prompt(instruction, actions)
        return tokenizer.apply_chat_template([{"role": "user", "content": user}], tokenize=False, add_generation_prompt=True)
    if recipe == "navila":
        per_frame = "<image>" * (counts["image"] // num_frames)
        extra = "".join(f" {name}: {text}\n" for name, text in (("Depth", depth), ("Point cloud", points)) if text)
        question = navila_question(" ".join(instruction.split()), [per_frame] * num_frames,
                                   ("\n" + extra if extra else "\n") + cot.output_format_text(actions))
        return navila_conversation(question)
    raise ValueError(f"--policy.prompt_recipe={recipe!r}: expected one of {PROMPT_RECIPES}")
