"""The CoT contract: the one home of MobileVLA-R1's reasoning-execution format.

Canonical completion (paper, section 3; what we write as training targets)::

    <think>...</think><answer>{"velocity": [vx, vy, wz], "action": "<label>"}</answer>

with ``vx``, ``vy`` in m/s (forward, left), ``wz`` in rad/s (counter-clockwise), numbers rounded to
2 decimals, and ``<label>`` one of the action vocabulary. The parsed command is the action vector
``[vx, vy, wz, action_id]`` used everywhere (datasets, envs, robot, policy output).

The parser is tolerant: it also reads the forms found in public data (``shared/docs/REFERENCE.md``
section 2): a ``[vx, vy, wz, "label"]`` list, QUARD's 12-value command list (terminate flag first), the
authors' 12-float GRPO command list, and NaVILA's text primitives (``move forward 75 cm``,
``turn left 30 degree``, ``stop``), which carry a duration. It never raises, rejects non-finite numbers,
clamps to :class:`VelocityLimits`, and a failed parse yields the safe command: stop.

Everything else (policy decoder, rewards, converters, data engine, envs) imports this module; none
re-implements the grammar.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

THINK_OPEN, THINK_CLOSE = "<think>", "</think>"
ANSWER_OPEN, ANSWER_CLOSE = "<answer>", "</answer>"

#: Default action vocabulary: our tasks plus the Unitree Go2 sport-mode gestures. ``action_id`` is the index.
DEFAULT_ACTIONS: tuple[str, ...] = ("move", "stop", "crawl", "unload", "hello", "stretch", "jump", "dance")
#: Labels found in the wild (the authors' code) and the canonical label they mean.
ACTION_ALIASES: dict[str, str] = {"go forward": "move", "turn left": "move", "turn right": "move"}

#: NaVILA's evaluation mapping of its text primitives to legged velocities (REFERENCE section 2).
NAVILA_FORWARD_SPEED_MPS = 0.5
NAVILA_TURN_SPEED_RADPS = math.pi / 6
NAVILA_FORWARD_CM = (25, 50, 75)
NAVILA_TURN_DEG = (15, 30, 45)

#: How close the answer's velocity must be to the ground truth (per component, m/s or rad/s) to pass
#: the data filter.
DEFAULT_VELOCITY_TOLERANCE = 0.15


@dataclass(frozen=True)
class VelocityLimits:
    """Absolute limits of the command: |vx| <= vx (m/s), |vy| <= vy (m/s), |wz| <= wz (rad/s)."""

    vx: float = 1.0
    vy: float = 0.5
    wz: float = 1.5

    def as_array(self) -> np.ndarray:
        return np.array([self.vx, self.vy, self.wz], dtype=np.float64)


DEFAULT_LIMITS = VelocityLimits()


@dataclass(frozen=True)
class ParsedCommand:
    """The typed result of :func:`parse_completion`.

    Attributes:
        velocity: ``(vx, vy, wz)`` in m/s, m/s, rad/s, finite and within the limits.
        action: canonical action label (``"stop"`` when the parse failed).
        action_id: index of ``action`` in the vocabulary used for parsing.
        duration_s: how long the command is meant to be held (NaVILA primitives), else ``None``.
        ok: whether a command could be read at all (``False`` -> the safe stop command).
        exact_format: whether the text is exactly the canonical template with a canonical answer.
        reason: why ``ok`` or ``exact_format`` is false (``None`` when both are true).
        clamped: whether a velocity component was clamped to the limits.
        think: the reasoning text inside ``<think>`` ("" when absent).
        source_form: which grammar matched (``"canonical"``, ``"list"``, ``"quard12"``, ``"grpo12"``,
            ``"navila"``, ``"label"``) or ``None``.
    """

    velocity: tuple[float, float, float]
    action: str
    action_id: int
    duration_s: float | None = None
    ok: bool = False
    exact_format: bool = False
    reason: str | None = None
    clamped: bool = False
    think: str = ""
    source_form: str | None = None

    def as_vector(self) -> np.ndarray:
        """``[vx, vy, wz, action_id]`` as float32, shape (4,)."""
        return np.array([*self.velocity, float(self.action_id)], dtype=np.float32)


# --------------------------------------------------------------------------------------------------
# Vocabulary helpers
# --------------------------------------------------------------------------------------------------


def canonical_action(label: object, actions: Sequence[str] = DEFAULT_ACTIONS) -> str | None:
    """Map a label (any case, an alias, or an integer id) to its canonical label; ``None`` if unknown."""
    if isinstance(label, (int, np.integer)) and not isinstance(label, bool):
        return actions[int(label)] if 0 <= int(label) < len(actions) else None
    if isinstance(label, (float, np.floating)) and math.isfinite(label) and float(label).is_integer():
        return canonical_action(int(label), actions)
    if not isinstance(label, str):
        return None
    text = " ".join(label.strip().lower().replace("_", " ").split())
    if text in actions:
        return text
    alias = ACTION_ALIASES.get(text)
    return alias if alias in actions else None


def action_id(label: object, actions: Sequence[str] = DEFAULT_ACTIONS) -> int:
    """Index of ``label`` in ``actions``; raises ``ValueError`` naming the valid labels if unknown."""
    canonical = canonical_action(label, actions)
    if canonical is None:
        raise ValueError(f"unknown action {label!r}; expected one of {list(actions)} or {list(ACTION_ALIASES)}")
    return list(actions).index(canonical)


def action_label(action_index: int | float, actions: Sequence[str] = DEFAULT_ACTIONS) -> str:
    """Label of an ``action_id``; an out-of-range or non-finite id gives ``"stop"`` when it exists."""
    label = canonical_action(action_index, actions)
    if label is not None:
        return label
    return "stop" if "stop" in actions else actions[0]


def _stop_id(actions: Sequence[str]) -> int:
    return list(actions).index("stop") if "stop" in actions else 0


# --------------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------------


def _round2(x: float) -> float:
    value = round(float(x), 2)
    return 0.0 if value == 0 else value  # no "-0.0" in targets


def format_answer(vx: float, vy: float, wz: float, action: str) -> str:
    """The canonical JSON inside ``<answer>``: ``{"velocity": [vx, vy, wz], "action": "<label>"}``."""
    label = canonical_action(action)
    label = label if label is not None else str(action)
    return json.dumps({"velocity": [_round2(vx), _round2(vy), _round2(wz)], "action": label})


def format_completion(think: str, vx: float, vy: float, wz: float, action: str) -> str:
    """The whole canonical completion ``<think>think</think><answer>{...}</answer>``."""
    think = think.replace(THINK_OPEN, "").replace(THINK_CLOSE, "").strip()
    return f"{THINK_OPEN}{think}{THINK_CLOSE}{ANSWER_OPEN}{format_answer(vx, vy, wz, action)}{ANSWER_CLOSE}"


def completion_for_action_vector(vector: Sequence[float], think: str = "", actions: Sequence[str] = DEFAULT_ACTIONS) -> str:
    """Canonical completion for a dataset ``action`` vector ``[vx, vy, wz, action_id]`` (empty think by default)."""
    safe = safe_command(vector, actions)
    return format_completion(think, float(safe[0]), float(safe[1]), float(safe[2]), action_label(safe[3], actions))


def output_format_text(actions: Sequence[str] = DEFAULT_ACTIONS) -> str:
    """The sentence that asks for the CoT contract's output: reasoning in <think>, the command in <answer>."""
    return (
        f"Reason step by step inside {THINK_OPEN}{THINK_CLOSE}, then give the next command inside "
        f"{ANSWER_OPEN}{ANSWER_CLOSE} as {{\"velocity\": [vx, vy, wz], \"action\": \"<label>\"}} "
        f"(vx, vy in m/s, wz in rad/s). Actions: {', '.join(actions)}."
    )


def build_user_prompt(instruction: str, actions: Sequence[str] = DEFAULT_ACTIONS) -> str:
    """Text of the user turn: the instruction, the required output format and the action space.

    Modality placeholders (``<image>``, ``<depth>``, ``<points>``) are added by the policy's processor.
    """
    instruction = " ".join(str(instruction).split())
    return f"Instruction: {instruction}\n" + output_format_text(actions)


# --------------------------------------------------------------------------------------------------
# Reading (never raises)
# --------------------------------------------------------------------------------------------------

_CANONICAL_RE = re.compile(r"^\s*<think>(.*?)</think>\s*<answer>(.*?)</answer>\s*$", re.DOTALL)
_ANSWER_RE = re.compile(r"<answer>(.*?)(?:</answer>|$)", re.DOTALL)
_THINK_RE = re.compile(r"<think>(.*?)</think>", re.DOTALL)
_NUMBER = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?|[-+]?(?:nan|inf|infinity)"
_LIST_RE = re.compile(r"\[([^\[\]]*)\]", re.DOTALL)
_NAVILA_MOVE_RE = re.compile(r"move\s+forward\s+(" + _NUMBER + r")\s*(cm|centimet(?:er|re)s?|m|met(?:er|re)s?)\b", re.I)
_NAVILA_TURN_RE = re.compile(r"turn\s+(left|right)\s+(" + _NUMBER + r")\s*(deg(?:ree)?s?|°)", re.I)
_NAVILA_STOP_RE = re.compile(r"\bstop\b", re.I)


class _ParseError(Exception):
    """Internal: why a form could not be read."""


def _finite_floats(values: Sequence[object], what: str) -> list[float]:
    out = []
    for value in values:
        if isinstance(value, bool) or not isinstance(value, (int, float, str)):
            raise _ParseError(f"{what}: {value!r} is not a number")
        try:
            number = float(value)
        except (TypeError, ValueError) as exc:
            raise _ParseError(f"{what}: {value!r} is not a number") from exc
        if not math.isfinite(number):
            raise _ParseError(f"{what}: non-finite number {value!r}")
        out.append(number)
    return out


def _read_json_answer(answer: str, actions: Sequence[str]) -> tuple[list[float], str, bool]:
    """Canonical ``{"velocity": [...], "action": ...}``. Returns (velocity, label, label_was_canonical)."""
    try:
        obj = json.loads(answer)
    except (ValueError, RecursionError) as exc:
        raise _ParseError(f"answer is not JSON: {exc}") from exc
    if not isinstance(obj, dict):
        raise _ParseError("answer JSON is not an object")
    if "velocity" not in obj or "action" not in obj:
        raise _ParseError("answer JSON lacks 'velocity' or 'action'")
    velocity = obj["velocity"]
    if not isinstance(velocity, list) or len(velocity) != 3:
        raise _ParseError("'velocity' must be a list of 3 numbers")
    label = canonical_action(obj["action"], actions)
    if label is None:
        raise _ParseError(f"action {obj['action']!r} is not in the action space {list(actions)}")
    exact_label = isinstance(obj["action"], str) and obj["action"] == label and set(obj) == {"velocity", "action"}
    return _finite_floats(velocity, "velocity"), label, exact_label


def _read_list_answer(text: str, actions: Sequence[str]) -> tuple[list[float], str, str]:
    """``[vx, vy, wz, "label"]``, QUARD's 12 (or 11) values, or the authors' 12 floats."""
    match = _LIST_RE.search(text)
    if match is None:
        raise _ParseError("no list found")
    items = [item.strip().strip("'\"") for item in match.group(1).split(",") if item.strip()]
    if len(items) == 4:
        velocity = _finite_floats(items[:3], "velocity")
        label = canonical_action(items[3], actions)
        if label is None:
            try:
                label = canonical_action(float(items[3]), actions)
            except ValueError:
                label = None
        if label is None:
            raise _ParseError(f"action {items[3]!r} is not in the action space {list(actions)}")
        return velocity, label, "list"
    values = _finite_floats(items, "command")
    stop = "stop" if "stop" in actions else actions[0]
    move = "move" if "move" in actions else actions[0]
    # QUARD: terminate, dx, dy, dyaw, body_height, step_frequency, gait x3, footswing, pitch, stance_width.
    # Authors' GRPO: x_vel, y_vel, yaw_vel, body_height, step_frequency, gait x3, footswing, pitch, roll, stance.
    # Told apart by QUARD's step frequency (index 5, 1-5 Hz) where the 12-float form holds a gait phase (0-1).
    if len(values) == 12 and values[0] in (0.0, 1.0) and 1.0 < values[5] <= 5.0:
        return values[1:4], (stop if values[0] == 1.0 else move), "quard12"
    if len(values) == 11:  # QUARD's 11 values without the terminate flag
        return values[0:3], move, "quard11"
    if len(values) == 12:
        return values[0:3], move, "grpo12"
    raise _ParseError(f"a command list has 4, 11 or 12 values, got {len(values)}")


def _snap(value: float, allowed: Sequence[int]) -> int:
    return min(allowed, key=lambda a: abs(a - value))


def _read_navila(text: str, actions: Sequence[str]) -> tuple[list[float], str, float | None]:
    """NaVILA primitives; amounts snap to NaVILA's sets as its evaluation does."""
    move = "move" if "move" in actions else actions[0]
    if m := _NAVILA_MOVE_RE.search(text):
        amount = _finite_floats([m.group(1)], "distance")[0]
        cm = amount if m.group(2).lower().startswith("c") else amount * 100.0
        cm = _snap(cm, NAVILA_FORWARD_CM)
        return [NAVILA_FORWARD_SPEED_MPS, 0.0, 0.0], move, cm / 100.0 / NAVILA_FORWARD_SPEED_MPS
    if m := _NAVILA_TURN_RE.search(text):
        degrees = _snap(_finite_floats([m.group(2)], "angle")[0], NAVILA_TURN_DEG)
        sign = 1.0 if m.group(1).lower() == "left" else -1.0
        return [0.0, 0.0, sign * NAVILA_TURN_SPEED_RADPS], move, math.radians(degrees) / NAVILA_TURN_SPEED_RADPS
    if _NAVILA_STOP_RE.search(text) and "stop" in actions:
        return [0.0, 0.0, 0.0], "stop", None
    raise _ParseError("no NaVILA primitive found")


def _read_bare_label(text: str, actions: Sequence[str]) -> str:
    label = canonical_action(text, actions)
    if label is None:
        raise _ParseError("not a bare action label")
    return label


def _clamp(velocity: Sequence[float], limits: VelocityLimits) -> tuple[tuple[float, float, float], bool]:
    bound = limits.as_array()
    raw = np.asarray(velocity, dtype=np.float64)
    clipped = np.clip(raw, -bound, bound)
    return (float(clipped[0]), float(clipped[1]), float(clipped[2])), bool(np.any(clipped != raw))


def stop_command(actions: Sequence[str] = DEFAULT_ACTIONS, reason: str | None = None, think: str = "") -> ParsedCommand:
    """The safe command: zero velocity and ``stop``."""
    stop_label = "stop" if "stop" in actions else actions[0]
    return ParsedCommand((0.0, 0.0, 0.0), stop_label, _stop_id(actions), None, False, False, reason, False, think, None)


def parse_completion(
    text: object,
    actions: Sequence[str] = DEFAULT_ACTIONS,
    limits: VelocityLimits = DEFAULT_LIMITS,
) -> ParsedCommand:
    """Read a command from model output or dataset text. Never raises; a failure gives stop.

    Tries, in order: the answer's canonical JSON, a command list, a NaVILA primitive, a bare label.
    The answer is the text inside ``<answer>`` when present (an unclosed ``<answer>`` still counts),
    else the whole text.
    """
    try:
        return _parse(text, tuple(actions), limits)
    except Exception as exc:  # noqa: BLE001 - untrusted input: the contract is "never raises"
        return stop_command(tuple(actions) or DEFAULT_ACTIONS, reason=f"internal parse error: {type(exc).__name__}")


def _parse(text: object, actions: tuple[str, ...], limits: VelocityLimits) -> ParsedCommand:
    if not isinstance(text, str):
        return stop_command(actions, reason=f"expected a string, got {type(text).__name__}")
    think_match = _THINK_RE.search(text)
    think = think_match.group(1).strip() if think_match else ""
    canonical = _CANONICAL_RE.match(text)
    answer_match = _ANSWER_RE.search(text)
    answer = (canonical.group(2) if canonical else answer_match.group(1) if answer_match else text).strip()

    errors: list[str] = []
    velocity: list[float] | None = None
    label = None
    duration = None
    form = None
    exact = False
    try:
        velocity, label, exact_label = _read_json_answer(answer, actions)
        form, exact = "canonical", bool(canonical) and exact_label and THINK_OPEN not in canonical.group(1)
    except _ParseError as err:
        errors.append(str(err))
    for reader in (_read_list_answer, _read_navila):
        if velocity is not None:
            break
        try:
            if reader is _read_list_answer:
                velocity, label, form = reader(answer, actions)
            else:
                velocity, label, duration = reader(answer, actions)
                form = "navila"
        except _ParseError as err:
            errors.append(str(err))
    if velocity is None:
        try:
            label, velocity, form = _read_bare_label(answer, actions), [0.0, 0.0, 0.0], "label"
        except _ParseError:
            return stop_command(actions, reason="; ".join(errors), think=think)

    clamped_velocity, was_clamped = _clamp(velocity, limits)
    if label == "stop":
        clamped_velocity = (0.0, 0.0, 0.0)
    if exact:
        reason = None
    elif not canonical:
        reason = "text does not match <think>...</think><answer>...</answer>"
    else:
        reason = f"answer is not the canonical JSON (read as {form})"
    return ParsedCommand(
        velocity=clamped_velocity,
        action=label,
        action_id=actions.index(label),
        duration_s=duration,
        ok=True,
        exact_format=exact,
        reason=reason,
        clamped=was_clamped,
        think=think,
        source_form=form,
    )


def verify_completion(
    text: object,
    actions: Sequence[str] = DEFAULT_ACTIONS,
    limits: VelocityLimits = DEFAULT_LIMITS,
    gt_velocity: Sequence[float] | None = None,
    gt_action: object = None,
    velocity_tol: float = DEFAULT_VELOCITY_TOLERANCE,
) -> tuple[bool, str]:
    """The paper's rule-based CoT filter. Returns ``(accepted, reason)``; never raises.

    Checks: tags present and ordered (the canonical template), the answer parses, the action is in the
    action space, numbers are finite and within the limits (out of limits is rejected, not clamped),
    the think is not empty, and, when given, the velocity is within ``velocity_tol`` of ``gt_velocity``
    per component and the action equals ``gt_action``.
    """
    parsed = parse_completion(text, actions, limits)
    if not isinstance(text, str) or not _CANONICAL_RE.match(text):
        return False, "tags missing or out of order: expected <think>...</think><answer>...</answer>"
    if not parsed.ok:
        return False, f"answer does not parse: {parsed.reason}"
    if not parsed.exact_format:
        return False, f"answer is not canonical: {parsed.reason}"
    if parsed.clamped:
        return False, f"velocity outside the limits {limits}"
    if not parsed.think:
        return False, "empty <think>"
    if gt_velocity is not None:
        try:
            gt = np.asarray(gt_velocity, dtype=np.float64).reshape(3)
        except (TypeError, ValueError):
            return False, f"ground-truth velocity {gt_velocity!r} is not 3 numbers"
        diff = np.abs(np.asarray(parsed.velocity) - gt)
        if not np.all(diff <= velocity_tol + 1e-9):
            return False, f"velocity {list(parsed.velocity)} differs from ground truth {gt.tolist()} by more than {velocity_tol}"
    if gt_action is not None:
        expected = canonical_action(gt_action, actions)
        if parsed.action != expected:
            return False, f"action {parsed.action!r} differs from ground truth {expected!r}"
    return True, "ok"


def safe_command(
    vector: object,
    actions: Sequence[str] = DEFAULT_ACTIONS,
    limits: VelocityLimits = DEFAULT_LIMITS,
) -> np.ndarray:
    """Sanitise an action vector ``[vx, vy, wz, action_id]`` before it reaches an env or a robot.

    Non-finite or malformed input gives the stop command; velocities are clamped to ``limits``; the
    action id is rounded to the nearest integer and one outside the vocabulary becomes stop. Returns
    float32, shape (4,). Never raises.
    """
    stop = np.array([0.0, 0.0, 0.0, float(_stop_id(actions))], dtype=np.float32)
    try:
        arr = np.asarray(vector, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        return stop
    if arr.shape[0] < 3 or not np.all(np.isfinite(arr)):
        return stop
    velocity, _ = _clamp(arr[:3], limits)
    # A regression policy (ACT) outputs a continuous id: the nearest integer counts; out of range is stop.
    action_index = round(arr[3]) if arr.shape[0] > 3 else (list(actions).index("move") if "move" in actions else 0)
    label = canonical_action(int(action_index), actions)
    if label is None:
        return stop
    if label == "stop":
        velocity = (0.0, 0.0, 0.0)
    return np.array([*velocity, float(list(actions).index(label))], dtype=np.float32)


def completion_text(completion: object) -> str:
    """The text of a TRL completion: a string, or a conversational list of ``{"role", "content"}``."""
    if isinstance(completion, str):
        return completion
    if isinstance(completion, list) and completion and isinstance(completion[-1], dict):
        content = completion[-1].get("content", "")
        return content if isinstance(content, str) else ""
    return ""


__all__ = [
    "ACTION_ALIASES",
    "DEFAULT_ACTIONS",
    "DEFAULT_LIMITS",
    "ParsedCommand",
    "VelocityLimits",
    "action_id",
    "action_label",
    "build_user_prompt",
    "output_format_text",
    "canonical_action",
    "completion_for_action_vector",
    "completion_text",
    "format_answer",
    "format_completion",
    "parse_completion",
    "safe_command",
    "stop_command",
    "verify_completion",
]
