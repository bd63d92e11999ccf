"""scripts/gradient_agreement.py: per-start policy gradients of the episodes mode and how much of them is signal."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from cli_env import cli_env, load_script, refusal
from grpo_stage_helpers import expert_dataset, sft_checkpoint  # noqa: F401

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "gradient_agreement.py"
agreement_script = load_script(SCRIPT, "gradient_agreement")


def test_signal_and_noise_are_recovered_from_the_gram_matrix_of_known_gradients():
    rng = np.random.default_rng(0)
    dims, starts = 4000, 64
    mu = rng.normal(size=dims) * 0.2  # |mu|^2 about 160
    grads = mu + rng.normal(size=(starts, dims))  # sigma^2 = 4000 per start
    mu2, sigma2 = float(mu @ mu), float(dims)
    out = agreement_script.agreement(grads @ grads.T, batch=4)
    assert out["signal_mu2"] == pytest.approx(mu2, rel=0.15)
    assert out["noise_sigma2"] == pytest.approx(sigma2, rel=0.05)
    expected = mu2 / (mu2 + sigma2 / 4)
    assert out["expected_cosine_4"] == pytest.approx(expected, rel=0.15)
    assert out["measured_step_cosine"] == pytest.approx(expected, abs=0.03)  # 16 disjoint 4-start steps, 120 pairs
    assert out["starts_for_cosine_half"] == pytest.approx(sigma2 / mu2, rel=0.2)
    low, high = agreement_script.bootstrap(grads @ grads.T, batch=4, draws=300)["expected_cosine_4"]
    assert low <= out["expected_cosine_4"] <= high

    # two tasks pulling opposite ways: each task's mean gradient is found, and their cosine is about -1
    tasks = ["crawl", "distinguish"] * (starts // 2)
    pull = {"crawl": mu, "distinguish": -mu}
    opposed = np.stack([pull[t] for t in tasks]) + rng.normal(size=(starts, dims))
    by_task = agreement_script.task_agreement(opposed @ opposed.T, tasks)
    assert by_task["tasks"] == ["crawl", "distinguish"] and by_task["starts"] == [32, 32]
    assert by_task["dot"][0][0] == pytest.approx(mu2, rel=0.3) and by_task["dot"][0][1] == pytest.approx(-mu2, rel=0.3)
    assert by_task["cosine"][0][1] == pytest.approx(-1.0, abs=0.3) and by_task["cosine"][0][0] == 1.0
    assert agreement_script.agreement(opposed @ opposed.T, batch=4)["signal_mu2"] == pytest.approx(0.0, abs=0.3 * mu2)

    noise_only = rng.normal(size=(starts, dims))
    none = agreement_script.agreement(noise_only @ noise_only.T, batch=4)
    assert abs(none["measured_step_cosine"]) < 0.03 and abs(none["signal_mu2"]) < 0.05 * none["noise_sigma2"]


def test_the_per_start_gradients_add_up_to_the_steps_grpo_loss_gradient(sft_checkpoint):
    """On real sampled episodes: sum_b g_b / tokens is the gradient of `grpo_loss` over the whole step, its KL term
    included (0 at the checkpoint: the fresh adapter is the reference)."""
    from lerobot_mobilevla.rl.episodes import EpisodeSettings, EpisodeWorld
    from lerobot_mobilevla.rl.grpo import Reference, answer_spans, answer_token_id, grpo_loss, score_completions, token_logps
    from lerobot_mobilevla.rl.policy_bridge import bound_rewards, load_for_grpo
    from lerobot_mobilevla.rl.stage import parse_stage_config, reward_functions_for

    settings = parse_stage_config({"num_generations": 3, "samples_per_step": 2, "max_completion_length": 40,
                                   "rewards": ["success", "progress", "format"]}, "episodes")
    cfg = settings.grpo
    torch.manual_seed(0)
    policy, pre, _ = load_for_grpo(sft_checkpoint)
    world = EpisodeWorld(policy, pre, EpisodeSettings(task="go_to,crawl", hold_steps=3, seed=3, max_decisions=4,
                                                      decisions_per_episode=2))
    rewards = bound_rewards(reward_functions_for("episodes"), settings.reward_names, policy)
    signals = {"total": torch.ones(len(rewards))}
    source = world.start_source(2)
    for _ in range(6):  # a step whose episodes all stop at once has no spread: draw the next starts
        groups = world.generate_fn(policy.model, policy.tokenizer, next(source), cfg)
        advantages = agreement_script.signal_advantages(score_completions(rewards, groups), signals, 3, cfg.scale_rewards)
        if advantages["total"].abs().sum() > 0:
            break
    world.close()
    assert advantages["total"].abs().sum() > 0  # some group has a spread: the gradient is not trivially 0
    policy.model.eval()  # LoRA dropout off: the two ways of computing must see the same network
    spans = answer_spans(groups.completion_ids, groups.completion_mask, answer_token_id(policy.tokenizer))
    assert torch.equal(spans["think"] + spans["answer"], groups.completion_mask)
    answer_id = policy.tokenizer.convert_tokens_to_ids("<answer>")
    for ids, think, answer in zip(groups.completion_ids, spans["think"], spans["answer"]):
        if answer.any():  # the answer span opens with <answer>; no <answer> in the think
            assert ids[answer.bool()][0] == answer_id and not (ids[think.bool()] == answer_id).any()
    split = agreement_script.start_gradients(policy.model, groups, advantages, 3 * 2, cfg, spans)
    per_start = split["total"]
    assert len(per_start) == 2 and len(split["total:think"]) == len(split["total:answer"]) == 2
    np.testing.assert_allclose(per_start[0], split["total:think"][0] + split["total:answer"][0], rtol=1e-5, atol=1e-9)

    model = policy.model
    params = [p for p in model.parameters() if p.requires_grad]
    input_ids = torch.cat([groups.prompt_ids, groups.completion_ids], dim=1)
    attention = torch.cat([groups.prompt_mask, groups.completion_mask], dim=1)
    width = groups.completion_ids.shape[1]
    logps = token_logps(model, input_ids, attention, groups.extras, width, cfg.temperature)
    ref_module, context = Reference(model).context(model)
    with torch.no_grad(), context:
        ref_logps = token_logps(ref_module, input_ids, attention, groups.extras, width, cfg.temperature)
    tokens = float(groups.completion_mask.sum())
    loss, _ = grpo_loss(logps, logps.detach(), ref_logps, advantages["total"], groups.completion_mask, cfg.epsilon,
                        cfg.beta, cfg.loss_type, normalizer=tokens)
    whole = torch.cat([g.reshape(-1) for g in torch.autograd.grad(loss, params)]).numpy()
    assert np.abs(whole).max() > 0
    np.testing.assert_allclose(sum(per_start) / tokens, whole, rtol=1e-3, atol=1e-6 * np.abs(whole).max())


@pytest.mark.e2e
def test_cli_writes_the_figures_and_the_gram_matrices(sft_checkpoint, tmp_path, capsys):
    config = {"seed": 5, "num_generations": 3, "samples_per_step": 2, "max_completion_length": 40,
              "rewards": ["success", "progress"], "online": {"task": "go_to", "hold_steps": 3, "max_decisions": 3,
                                                            "decisions_per_episode": 2}}
    out = tmp_path / "ga"
    done = subprocess.run([sys.executable, str(SCRIPT), "--policy-path", str(sft_checkpoint), "--starts", "4",
                           "--out", str(out), "--config-json", json.dumps(config)],
                          capture_output=True, text=True, env=cli_env(tmp_path), timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    report = json.loads((out / "gradient_agreement.json").read_text())
    assert report["starts"] == 4 and report["episodes"] == 12
    assert [r["seed"] for r in report["per_start"]] == [5, 6, 7, 8]
    names = {"total", "success", "progress"}
    assert set(report["signals"]) == names | {f"{n}:{span}" for n in names for span in ("think", "answer")}
    grams = np.load(out / "gram.npz")
    for name in ("total", "success", "progress"):
        gram = grams[name]
        assert gram.shape == (4, 4) and np.allclose(gram, gram.T)
        assert report["signals"][name]["signal_mu2"] == pytest.approx(gram[~np.eye(4, dtype=bool)].mean())
        assert np.diag(gram).min() >= 0
    assert len((out / "episodes.jsonl").read_text().splitlines()) == 2  # two 2-start batches, as a run logs them
    assert "starts a step for cosine 0.5" in done.stdout
    assert report["signals"]["total"]["tasks"]["tasks"] == ["go_to"]

    # the figures again from the saved Gram matrices alone, no policy
    (out / "gradient_agreement.json").write_text(json.dumps({k: v for k, v in report.items() if k != "signals"}))
    agreement_script.main(["--reanalyse", "--out", str(out)])  # in this process, as the refusals below
    recomputed = json.loads((out / "gradient_agreement.json").read_text())["signals"]
    assert json.dumps(recomputed, sort_keys=True) == json.dumps(report["signals"], sort_keys=True)  # NaN-safe
    missing = refusal(agreement_script.main, ["--reanalyse", "--out", str(tmp_path / "nothing")], capsys)
    assert "nothing/gradient_agreement.json not found" in missing
    refused = refusal(agreement_script.main, ["--policy-path", str(sft_checkpoint), "--starts", "3", "--out", str(out),
                                              "--config-json", json.dumps(config)], capsys)
    assert "--starts=3: expected at least two steps' worth" in refused
