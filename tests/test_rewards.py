"""The paper's movement, action and format rewards (TRL signature)."""

import math

import pytest

from lerobot_mobilevla.cot import format_completion
from lerobot_mobilevla.rewards import action_reward, format_reward, movement_reward, velocity_cosine


def test_velocity_cosine_cases():
    assert velocity_cosine([1, 0, 0], [2, 0, 0]) == pytest.approx(1.0)
    assert velocity_cosine([1, 0, 0], [-1, 0, 0]) == pytest.approx(-1.0)
    assert velocity_cosine([1, 0, 0], [0, 0, 1]) == pytest.approx(0.0)
    assert velocity_cosine([1, 1, 0], [1, 0, 0]) == pytest.approx(1 / math.sqrt(2))
    assert velocity_cosine([0, 0, 0], [0, 0, 0]) == 1.0  # both stand still
    assert velocity_cosine([0, 0, 0], [0.5, 0, 0]) == 0.0
    assert velocity_cosine([0.5, 0, 0], [0, 0, 0]) == 0.0


def test_rewards_on_a_group():
    completions = [
        format_completion("ahead", 0.5, 0.0, 0.0, "move"),  # right
        format_completion("turn", 0.0, 0.0, 0.5, "move"),  # orthogonal velocity
        format_completion("done", 0.0, 0.0, 0.0, "stop"),  # wrong action, zero velocity
        "The next action is move forward 50 cm.",  # parses, not canonical
        "<think>oops</think><answer>nonsense</answer>",  # does not parse
        [{"role": "assistant", "content": format_completion("chat", 0.4, 0.0, 0.0, "move")}],  # TRL conversational
    ]
    n = len(completions)
    gt_v = [[0.5, 0.0, 0.0]] * n
    gt_a = ["move"] * n
    assert movement_reward(None, completions, velocity=gt_v) == pytest.approx([1, 0, 0, 1, 0, 1])
    assert action_reward(None, completions, action=gt_a) == [1, 1, 0, 1, 0, 1]
    assert format_reward(None, completions) == [1, 1, 1, 0, 0, 1]
    assert action_reward(None, completions[:1], action=[0]) == [1.0]  # an action id is accepted too
