"""`--policy.stop_loss_weight`: the CE's frame weights against per-frame losses computed one frame at a time,
the plain token mean at weight 1, and the clear error for a weight that is not positive."""

from __future__ import annotations

import math

import pytest
import torch
from test_policy_inputs import make_config, observation

from lerobot_mobilevla import cot
from lerobot_mobilevla.policy import make_mobilevla_r1_pre_post_processors
from lerobot_mobilevla.policy.modeling_mobilevla_r1 import MobileVLAR1Policy

GO = [0.5, 0.0, 0.2, float(cot.action_id("move"))]
STOP = [0.0, 0.0, 0.0, float(cot.action_id("stop"))]


def frame_loss(policy: MobileVLAR1Policy, batch: dict, rows: list[int]) -> tuple[float, float, dict]:
    """(loss, target tokens summed over the rows, logs) of `policy.forward` on the given rows of `batch`."""
    def pick(value):
        if isinstance(value, torch.Tensor) and value.dim() > 0:
            return value[rows]
        return [value[i] for i in rows] if isinstance(value, list) else value

    sub = {k: pick(v) for k, v in batch.items()}
    with torch.no_grad():
        loss, logs = policy.forward(sub)
    return float(loss), logs["target_tokens"] * len(rows), logs


def test_stop_frames_count_weight_times_in_the_token_mean():
    torch.manual_seed(0)
    plain = MobileVLAR1Policy(make_config()).eval()
    weighted = MobileVLAR1Policy(make_config(stop_loss_weight=4.0)).eval()
    weighted.load_state_dict(plain.state_dict())
    pre, _ = make_mobilevla_r1_pre_post_processors(plain.config)
    batch = pre(observation(batch=2))
    batch["action"] = torch.tensor([GO, STOP], dtype=torch.float32)

    go_loss, go_tokens, _ = frame_loss(plain, batch, [0])
    stop_loss, stop_tokens, _ = frame_loss(plain, batch, [1])
    assert abs(go_loss - stop_loss) > 1e-3  # the frames' losses differ, so the weighting shows

    both_plain, _, _ = frame_loss(plain, batch, [0, 1])
    token_mean = (go_loss * go_tokens + stop_loss * stop_tokens) / (go_tokens + stop_tokens)
    assert math.isclose(both_plain, token_mean, rel_tol=1e-5)

    both_weighted, _, logs = frame_loss(weighted, batch, [0, 1])
    expected = (go_loss * go_tokens + 4.0 * stop_loss * stop_tokens) / (go_tokens + 4.0 * stop_tokens)
    assert math.isclose(both_weighted, expected, rel_tol=1e-5)
    assert logs["stop_frames"] == 0.5 and logs["ce_loss"] == logs["loss"]

    # a batch without a stop frame: the weighted loss is the plain token mean
    go_only, _, logs = frame_loss(weighted, batch, [0])
    assert math.isclose(go_only, go_loss, rel_tol=1e-5) and logs["stop_frames"] == 0.0

    # the weighted path trains like the plain one
    weighted.train()
    loss, _ = weighted.forward(batch)
    loss.backward()
    assert weighted.model.mm_projector[0].weight.grad.abs().sum() > 0


@pytest.mark.parametrize("weight", [0.0, -1.0, float("nan")])
def test_a_weight_that_is_not_positive_is_refused(weight):
    with pytest.raises(ValueError, match=r"--policy.stop_loss_weight=.*expected > 0"):
        make_config(stop_loss_weight=weight)
