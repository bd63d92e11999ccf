"""The three GRPO rewards of the paper (section 3.3), as pure functions with TRL's reward signature.

``f(prompts, completions, **columns) -> list[float]``, one value per completion. Completions are
strings or TRL's conversational lists. Ground truth comes from the columns:

- ``velocity``: per completion, the ground-truth ``[vx, vy, wz]`` (m/s, m/s, rad/s);
- ``action``: per completion, the ground-truth action (label, alias or integer id).

Every completion is read through :func:`lerobot_mobilevla.cot.parse_completion` (the one grammar).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from lerobot_mobilevla.cot import (
    DEFAULT_ACTIONS,
    DEFAULT_LIMITS,
    VelocityLimits,
    canonical_action,
    completion_text,
    parse_completion,
)

#: Below this norm (m/s or rad/s combined) a velocity vector counts as zero for the movement reward.
ZERO_VELOCITY_NORM = 1e-6


def _parse_all(completions: Sequence[object], actions: Sequence[str], limits: VelocityLimits) -> list:
    """Every completion (string or TRL conversational list) through the CoT contract's parser."""
    return [parse_completion(completion_text(c), actions, limits) for c in completions]


def velocity_cosine(predicted: Sequence[float], ground_truth: Sequence[float]) -> float:
    """Cosine similarity of two ``(vx, vy, wz)`` vectors, in [-1, 1].

    Zero-vector cases (norm below :data:`ZERO_VELOCITY_NORM`): both zero -> 1.0 (standing still was
    right); exactly one zero -> 0.0 (no direction to agree with).
    """
    p = np.asarray(predicted, dtype=np.float64).reshape(3)
    g = np.asarray(ground_truth, dtype=np.float64).reshape(3)
    p_norm, g_norm = float(np.linalg.norm(p)), float(np.linalg.norm(g))
    p_zero, g_zero = p_norm < ZERO_VELOCITY_NORM, g_norm < ZERO_VELOCITY_NORM
    if p_zero and g_zero:
        return 1.0
    if p_zero or g_zero:
        return 0.0
    return float(np.clip(np.dot(p, g) / (p_norm * g_norm), -1.0, 1.0))


def movement_reward(
    prompts: Sequence[object] | None,
    completions: Sequence[object],
    velocity: Sequence[Sequence[float]],
    actions: Sequence[str] = DEFAULT_ACTIONS,
    limits: VelocityLimits = DEFAULT_LIMITS,
    **_: object,
) -> list[float]:
    """``R_m``: cosine of predicted and ground-truth velocity; 0.0 when the completion does not parse."""
    parsed = _parse_all(completions, actions, limits)
    return [velocity_cosine(p.velocity, gt) if p.ok else 0.0 for p, gt in zip(parsed, velocity, strict=True)]


def action_reward(
    prompts: Sequence[object] | None,
    completions: Sequence[object],
    action: Sequence[object],
    actions: Sequence[str] = DEFAULT_ACTIONS,
    limits: VelocityLimits = DEFAULT_LIMITS,
    **_: object,
) -> list[float]:
    """``R_action``: 1.0 when the parsed action equals the ground-truth label, else 0.0."""
    parsed = _parse_all(completions, actions, limits)
    expected = [canonical_action(gt, actions) for gt in action]
    return [1.0 if p.ok and e is not None and p.action == e else 0.0 for p, e in zip(parsed, expected, strict=True)]


def format_reward(
    prompts: Sequence[object] | None,
    completions: Sequence[object],
    actions: Sequence[str] = DEFAULT_ACTIONS,
    limits: VelocityLimits = DEFAULT_LIMITS,
    **_: object,
) -> list[float]:
    """``R_format``: 1.0 when the text is the canonical template and its answer parses, else 0.0."""
    return [1.0 if p.ok and p.exact_format else 0.0 for p in _parse_all(completions, actions, limits)]


#: The paper's reward functions by name (for configs and the ablation).
REWARD_FUNCTIONS = {"movement": movement_reward, "action": action_reward, "format": format_reward}
