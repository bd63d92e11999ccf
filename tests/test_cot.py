"""The CoT contract: canonical format, tolerant parser, limits, verification (hypothesis properties)."""

import math

import numpy as np
import pytest
from hypothesis import example, given, settings, strategies as st

from lerobot_mobilevla import cot
from lerobot_mobilevla.cot import DEFAULT_ACTIONS, DEFAULT_LIMITS, VelocityLimits

LIMITS = DEFAULT_LIMITS.as_array()


def _assert_safe(parsed: cot.ParsedCommand, limits=LIMITS) -> None:
    vec = parsed.as_vector()
    assert vec.shape == (4,) and vec.dtype == np.float32
    assert np.all(np.isfinite(vec))
    assert np.all(np.abs(vec[:3]) <= limits + 1e-6)
    assert parsed.action in DEFAULT_ACTIONS and DEFAULT_ACTIONS[parsed.action_id] == parsed.action


@settings(max_examples=400, deadline=None)
@given(st.text())
def test_arbitrary_text_never_raises_and_is_safe(text):
    _assert_safe(cot.parse_completion(text))


_fragments = st.sampled_from(
    ["<think>", "</think>", "<answer>", "</answer>", "{", "}", "[", "]", ",", '"velocity":', '"action":',
     '"move"', '"stop"', "NaN", "Infinity", "-1e309", "1e400", "0.5", "-3", "move forward", "turn left",
     "degree", "cm", "stop", " ", "null", "true"]
)


@settings(max_examples=400, deadline=None)
@given(st.lists(st.one_of(_fragments, st.floats(allow_nan=True).map(str)), max_size=30).map("".join))
def test_structured_garbage_never_raises_and_is_safe(text):
    _assert_safe(cot.parse_completion(text))


_velocity = st.floats(min_value=-5, max_value=5, allow_nan=False)


@settings(max_examples=300, deadline=None)
@given(_velocity, _velocity, _velocity, st.sampled_from(DEFAULT_ACTIONS), st.text(alphabet=st.characters(blacklist_characters="<>"), max_size=60))
@example(0.0, 0.0, 0.225, "move", "")  # a half-way value, where the two roundings differ
def test_format_parse_round_trip(vx, vy, wz, label, think):
    text = cot.format_completion(think, vx, vy, wz, label)
    parsed = cot.parse_completion(text)
    assert parsed.ok and parsed.exact_format and parsed.action == label
    # the contract rounds as Python's round() does (0.225 -> 0.23, the float lies above .225), not numpy's
    # scale-then-round (0.225 -> 0.22)
    expected = np.clip([round(v, 2) for v in (vx, vy, wz)], -LIMITS, LIMITS)
    if label == "stop":
        expected = np.zeros(3)
    np.testing.assert_allclose(parsed.velocity, expected, atol=1e-9)
    _assert_safe(parsed)


@pytest.mark.parametrize("label", DEFAULT_ACTIONS)
def test_every_label_round_trips(label):
    parsed = cot.parse_completion(cot.format_completion("because", 0.3, -0.1, 0.2, label))
    assert parsed.exact_format and parsed.action == label and parsed.action_id == DEFAULT_ACTIONS.index(label)


def test_canonical_text_is_exactly_the_documented_template():
    assert cot.format_completion("go", 0.5, 0, -0.3, "move") == (
        '<think>go</think><answer>{"velocity": [0.5, 0.0, -0.3], "action": "move"}</answer>'
    )


@pytest.mark.parametrize(
    "text, velocity, action, duration",
    [
        ("The next action is move forward 75 cm.", (0.5, 0, 0), "move", 1.5),
        ("The next action is move forward 25 cm.", (0.5, 0, 0), "move", 0.5),
        ("The next action is turn left 30 degree.", (0, 0, math.pi / 6), "move", 1.0),
        ("The next action is turn right 45 degree.", (0, 0, -math.pi / 6), "move", 1.5),
        ("I think I should stop because I have finished the instruction.", (0, 0, 0), "stop", None),
    ],
)
def test_navila_primitives(text, velocity, action, duration):
    parsed = cot.parse_completion(text)
    assert parsed.ok and not parsed.exact_format and parsed.source_form == "navila"
    np.testing.assert_allclose(parsed.velocity, velocity, atol=1e-9)
    assert parsed.action == action and parsed.duration_s == duration


def test_list_forms():
    p = cot.parse_completion('<think>t</think><answer>[0.3, 0.1, 0.2, "turn left"]</answer>')
    assert p.ok and p.source_form == "list" and p.action == "move" and p.velocity == (0.3, 0.1, 0.2)
    # QUARD: terminate, dx, dy, dyaw, body_height, step_frequency, gait x3, footswing, pitch, stance_width
    quard = "[1, 0.4, 0.0, 0.1, 0.0, 3.0, 0.5, 0.0, 0.0, 0.08, 0.0, 0.25]"
    p = cot.parse_completion(quard)
    assert p.source_form == "quard12" and p.action == "stop" and p.velocity == (0, 0, 0)
    p = cot.parse_completion(quard.replace("[1,", "[0,"))
    assert p.source_form == "quard12" and p.action == "move" and p.velocity == (0.4, 0.0, 0.1)
    # The authors' 12 floats: x_vel, y_vel, yaw_vel, body_height, step_frequency, gait x3, ...
    p = cot.parse_completion("[0.6, -0.2, 0.3, 0.0, 3.0, 0.5, 0.0, 0.0, 0.08, 0.0, 0.0, 0.25]")
    assert p.source_form == "grpo12" and p.velocity == (0.6, -0.2, 0.3)


def test_aliases_and_bare_labels():
    assert cot.canonical_action("Go Forward") == "move"
    assert cot.canonical_action("turn_right") == "move"
    assert cot.parse_completion("<answer>stop</answer>").action == "stop"
    with pytest.raises(ValueError, match="expected one of"):
        cot.action_id("fly")


def test_non_finite_rejected_and_out_of_limit_clamped():
    nan = cot.parse_completion('<think>x</think><answer>{"velocity": [NaN, 0, 0], "action": "move"}</answer>')
    assert not nan.ok and nan.action == "stop" and nan.velocity == (0, 0, 0) and "non-finite" in nan.reason
    big = cot.parse_completion('<think>x</think><answer>{"velocity": [5, -9, 2], "action": "move"}</answer>')
    assert big.ok and big.clamped and big.velocity == (1.0, -0.5, 1.5)
    tight = cot.parse_completion(cot.format_completion("x", 0.9, 0, 0, "move"), limits=VelocityLimits(0.2, 0.1, 0.1))
    assert tight.velocity == (0.2, 0.0, 0.0)


def test_failed_parse_is_stop_with_reason():
    p = cot.parse_completion("<think>I am not sure</think><answer>{broken</answer>")
    assert not p.ok and p.action == "stop" and p.reason and p.think == "I am not sure"
    assert cot.parse_completion(None).action == "stop"


def test_verify_completion_rules():
    good = cot.format_completion("the box is 2 m ahead", 0.5, 0, 0.1, "move")
    assert cot.verify_completion(good, gt_velocity=[0.5, 0, 0.1], gt_action="move") == (True, "ok")
    cases = {
        "<answer>{}</answer><think>x</think>": "tags",
        '<think>x</think><answer>{"velocity": [0.5, 0, 0], "action": "fly"}</answer>': "parse",
        '<think>x</think><answer>{"velocity": [3, 0, 0], "action": "move"}</answer>': "limits",
        cot.format_completion("", 0.5, 0, 0, "move"): "empty",
    }
    for text, word in cases.items():
        ok, reason = cot.verify_completion(text)
        assert not ok and word in reason, (text, reason)
    ok, reason = cot.verify_completion(good, gt_velocity=[0.0, 0, 0.1])
    assert not ok and "ground truth" in reason
    ok, reason = cot.verify_completion(good, gt_action="stop")
    assert not ok and "action" in reason


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=0, max_size=6))
def test_safe_command_is_always_safe(values):
    out = cot.safe_command(values)
    assert out.shape == (4,) and np.all(np.isfinite(out)) and np.all(np.abs(out[:3]) <= LIMITS + 1e-6)
    assert 0 <= out[3] < len(DEFAULT_ACTIONS) and float(out[3]).is_integer()


def test_completion_for_action_vector_has_empty_think():
    text = cot.completion_for_action_vector([0.25, 0, -0.5, 0])
    assert text == '<think></think><answer>{"velocity": [0.25, 0.0, -0.5], "action": "move"}</answer>'


def test_safe_command_rounds_a_continuous_action_id():
    assert cot.safe_command([0.2, 0.0, 0.1, 0.3]).tolist() == pytest.approx([0.2, 0.0, 0.1, 0.0])  # move
    assert cot.safe_command([0.2, 0.0, 0.1, 2.4])[3] == DEFAULT_ACTIONS.index("crawl")
    assert cot.safe_command([0.2, 0.0, 0.1, 7.6])[3] == DEFAULT_ACTIONS.index("stop")  # rounds to 8: unknown
