"""GRPO's quantities against hand-computed values: advantages, clipping, k3 KL, the loss, masks, rewards."""

import math

import pytest
import torch
from trl.trainer.utils import nanstd as trl_nanstd

from lerobot_mobilevla.rl.grpo import (
    Groups,
    GRPOConfig,
    clipped_objective,
    completion_mask,
    effective_reward_weights,
    group_advantages,
    grpo_loss,
    per_token_kl,
    score_completions,
)

LOG = math.log


def test_group_advantages_by_hand():
    rewards = torch.tensor([1.0, 0.0, 0.0, 1.0, 2.0, 2.0, 2.0, 2.0])
    advantages, std = group_advantages(rewards, num_generations=4)
    s = math.sqrt(4 * 0.25 / 3)  # unbiased std of [1, 0, 0, 1]
    expected = [0.5 / (s + 1e-4), -0.5 / (s + 1e-4), -0.5 / (s + 1e-4), 0.5 / (s + 1e-4), 0, 0, 0, 0]
    assert advantages.tolist() == pytest.approx(expected, rel=1e-6)
    assert std.tolist() == pytest.approx([s] * 4 + [0.0] * 4, rel=1e-6)
    unscaled, _ = group_advantages(rewards, num_generations=4, scale_rewards="none")
    assert unscaled.tolist() == pytest.approx([0.5, -0.5, -0.5, 0.5, 0, 0, 0, 0])


def test_group_advantages_match_trl_and_skip_nan():
    rewards = torch.rand(5 * 8, generator=torch.Generator().manual_seed(0))
    advantages, _ = group_advantages(rewards, num_generations=8)
    grouped = rewards.view(5, 8)
    trl = (grouped - grouped.mean(1, keepdim=True)) / (trl_nanstd(grouped, dim=1).unsqueeze(1) + 1e-4)
    torch.testing.assert_close(advantages, trl.reshape(-1))
    batch, _ = group_advantages(rewards, num_generations=8, scale_rewards="batch")
    torch.testing.assert_close(batch, (rewards - grouped.mean(1).repeat_interleave(8)) / (rewards.std() + 1e-4))

    with_nan = torch.tensor([1.0, math.nan, 0.0, 1.0])  # an unscorable response: no advantage, not in the stats
    advantages, std = group_advantages(with_nan, num_generations=4)
    s = math.sqrt(((1 / 3) ** 2 * 2 + (2 / 3) ** 2) / 2)
    assert advantages.tolist() == pytest.approx([(1 / 3) / (s + 1e-4), 0.0, -(2 / 3) / (s + 1e-4), (1 / 3) / (s + 1e-4)])
    assert std[0].item() == pytest.approx(s)


def test_group_advantages_rejects_a_ragged_batch():
    with pytest.raises(ValueError, match="num_generations=4"):
        group_advantages(torch.zeros(6), num_generations=4)


def test_clipped_objective_by_hand():
    ratios = torch.tensor([[1.5, 0.5, 1.1], [1.5, 0.5, 1.1]])
    logps = torch.log(ratios)
    objective, ratio = clipped_objective(logps, torch.zeros_like(logps), torch.tensor([1.0, -1.0]), epsilon=0.2)
    torch.testing.assert_close(ratio, ratios)
    # A > 0: min(r, clip(r)) caps the gain at 1 + eps; A < 0: the loss is not capped below 1 - eps
    torch.testing.assert_close(objective, torch.tensor([[1.2, 0.5, 1.1], [-1.5, -0.8, -1.1]]))


def test_k3_kl_by_hand():
    logps = torch.tensor([LOG(0.5), LOG(0.25), LOG(0.1)])
    ref = torch.tensor([LOG(0.25), LOG(0.25), LOG(0.4)])
    expected = [0.5 - LOG(0.5) - 1, 0.0, 4.0 - LOG(4.0) - 1]
    assert per_token_kl(logps, ref).tolist() == pytest.approx(expected, rel=1e-6)
    # k3 is an unbiased estimator of KL(pi || ref): its mean under samples of pi is the exact KL
    p, q = torch.tensor([0.7, 0.2, 0.1]), torch.tensor([0.3, 0.3, 0.4])
    exact = float((p * (p / q).log()).sum())
    assert float((p * per_token_kl(p.log(), q.log())).sum()) == pytest.approx(exact, rel=1e-6)


def _hand_case():
    """Two completions, three tokens each; the second one ends after two tokens (mask 0 on the third)."""
    ratios = torch.tensor([[1.5, 0.5, 1.1], [1.5, 0.5, 1.1]])
    old = torch.log(torch.tensor([[0.2, 0.4, 0.5], [0.3, 0.3, 0.3]]))
    logps = old + torch.log(ratios)
    ref = old.clone()
    ref[0, 0] = logps[0, 0]  # kl 0 on that token
    mask = torch.tensor([[1, 1, 1], [1, 1, 0]])
    advantages = torch.tensor([1.0, -1.0])
    objective = [[1.2, 0.5, 1.1], [-1.5, -0.8, -1.1]]
    kl = [[0.0] + [r - LOG(r) - 1 for r in (1 / 0.5, 1 / 1.1)], [1 / 1.5 - LOG(1 / 1.5) - 1, 1 / 0.5 - LOG(1 / 0.5) - 1, 0.0]]
    beta = 0.04
    per_token = [[-o + beta * k for o, k in zip(orow, krow, strict=True)] for orow, krow in zip(objective, kl, strict=True)]
    return logps, old, ref, advantages, mask, beta, per_token, kl


def test_loss_dapo_and_grpo_by_hand():
    logps, old, ref, advantages, mask, beta, per_token, kl = _hand_case()
    kept = [per_token[0][0], per_token[0][1], per_token[0][2], per_token[1][0], per_token[1][1]]
    loss, stats = grpo_loss(logps, old, ref, advantages, mask, epsilon=0.2, beta=beta, loss_type="dapo")
    assert loss.item() == pytest.approx(sum(kept) / 5, rel=1e-5)  # token mean over the batch
    loss, _ = grpo_loss(logps, old, ref, advantages, mask, epsilon=0.2, beta=beta, loss_type="grpo")
    seq_means = [sum(per_token[0]) / 3, (per_token[1][0] + per_token[1][1]) / 2]
    assert loss.item() == pytest.approx(sum(seq_means) / 2, rel=1e-5)  # mean of per-sequence means
    assert stats["tokens"].item() == 5
    assert stats["clipped"].item() == 2  # (1.5, A>0) and (0.5, A<0); masked tokens never count
    assert stats["kl"].item() == pytest.approx(sum(kl[0]) + kl[1][0] + kl[1][1], rel=1e-5)


def test_loss_gradient_at_ratio_one_is_the_policy_gradient():
    """On-policy (ratio 1, beta 0) the dapo loss's gradient w.r.t. each log-prob is -A / tokens."""
    logps = torch.log(torch.tensor([[0.2, 0.4], [0.3, 0.3]])).requires_grad_()
    advantages = torch.tensor([2.0, -1.0])
    loss, _ = grpo_loss(logps, logps.detach(), None, advantages, torch.ones(2, 2), 0.2, 0.0, "dapo")
    loss.backward()
    torch.testing.assert_close(logps.grad, torch.tensor([[-0.5, -0.5], [0.25, 0.25]]))


def test_micro_batches_add_up_to_the_whole_batch():
    logps, old, ref, advantages, mask, beta, _, _ = _hand_case()
    for loss_type, normalizer in (("dapo", float(mask.sum())), ("grpo", 2.0)):
        whole, _ = grpo_loss(logps, old, ref, advantages, mask, 0.2, beta, loss_type)
        parts = [
            grpo_loss(logps[i : i + 1], old[i : i + 1], ref[i : i + 1], advantages[i : i + 1], mask[i : i + 1], 0.2, beta, loss_type, normalizer)[0]
            for i in range(2)
        ]
        assert (parts[0] + parts[1]).item() == pytest.approx(whole.item(), rel=1e-6)


def test_completion_mask_stops_after_the_first_eos():
    ids = torch.tensor([[5, 2, 7, 2], [5, 6, 7, 8], [2, 0, 0, 0]])
    assert completion_mask(ids, [2]).tolist() == [[1, 1, 0, 0], [1, 1, 1, 1], [1, 0, 0, 0]]


def _groups(completions):
    n = len(completions)
    ids = torch.ones(n, 3, dtype=torch.long)
    return Groups(ids, ids, ids, ids, {}, ["p"] * n, completions, {"velocity": [[0.5, 0.0, 0.0]] * n})


def test_score_completions_columns_and_bad_outputs():
    def half(prompts, completions, **_):
        return [0.5] * len(completions)

    def maybe(prompts, completions, velocity, completion_ids, **_):
        assert completion_ids == [[1, 1, 1]] * len(completions) and velocity[0] == [0.5, 0.0, 0.0]
        return [None, 1.0]

    rewards = score_completions([half, maybe], _groups(["a", "b"]))
    assert rewards.shape == (2, 2) and rewards[:, 0].tolist() == [0.5, 0.5]
    assert math.isnan(rewards[0, 1]) and rewards[1, 1] == 1.0

    with pytest.raises(ValueError, match=r"reward function short returned list of length 1; expected a list of 2"):
        score_completions([lambda_named("short", [0.0])], _groups(["a", "b"]))
    with pytest.raises(ValueError, match="reward function words returned a non-number"):
        score_completions([lambda_named("words", ["high", "low"])], _groups(["a", "b"]))
    with pytest.raises(ValueError, match="infinite"):
        score_completions([lambda_named("inf", [math.inf, 0.0])], _groups(["a", "b"]))


def lambda_named(name, values):
    def func(prompts, completions, **_):
        return list(values)

    func.__name__ = name
    return func


def test_reward_weights_and_switches():
    cfg = GRPOConfig(reward_weights=[1.0, 2.0, 0.5], reward_switches=[True, False, True])
    assert effective_reward_weights(cfg, 3).tolist() == [1.0, 0.0, 0.5]
    assert effective_reward_weights(GRPOConfig(), 2).tolist() == [1.0, 1.0]
    with pytest.raises(ValueError, match="3 reward functions but 2 reward_weights"):
        effective_reward_weights(GRPOConfig(reward_weights=[1.0, 1.0]), 3)


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [("loss_type", "ppo", "loss_type='ppo'"), ("scale_rewards", "mean", "scale_rewards"), ("num_generations", 1, "at least 2"),
     ("temperature", 0.0, "temperature"), ("epsilon", 1.5, "epsilon"), ("max_grad_norm", 0.0, "max_grad_norm")],
)
def test_config_rejects_bad_values(field, value, match):
    with pytest.raises(ValueError, match=match):
        GRPOConfig(**{field: value})
