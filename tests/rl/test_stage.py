"""The GRPO stage (`python -m lerobot_mobilevla.rl.stage`) on a tiny SFT checkpoint of our MuJoCo expert data:
the checkpoint it writes reloads with its new adapter and acts; the SFT (base) weights stay as they were;
the reward ablation is a flag; an interrupted run resumes; the format reward rises; rounds of same-init runs are
averaged and the next round starts from the average; removed options are refused with the tag that keeps them."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from cli_env import cli_env, refusal
from grpo_stage_helpers import IMAGE_SIZE, NUM_POINTS, REPO_ID, run_stage_cli, stage_args as stage_cli_args
from safetensors.torch import load_file

from lerobot_mobilevla.rl.stage import main as stage_main
from lerobot_mobilevla.rl.stage_config import REMOVED_TAG, load_stage_config

GRPO_SMALL = {"num_generations": 4, "samples_per_step": 2, "max_completion_length": 40, "learning_rate": 1e-2,
              "log_every": 0, "progress": False}


def stage_args(checkpoint, dataset, out, grpo: dict, **fields) -> list[str]:
    """The offline stage's CLI arguments: `grpo` the loop's fields, `fields` other StageConfig fields."""
    return stage_cli_args(checkpoint, out, {"grpo": grpo, **fields}, dataset)


def log_records(out) -> list[dict]:
    return [json.loads(line) for line in (out / "grpo_log.jsonl").read_text().splitlines()]


def base_key(grpo_key: str) -> str:
    """A GRPO checkpoint key without peft's wrapping: the SFT checkpoint's key of the same weight."""
    return grpo_key.replace("base_model.model.", "").replace(".base_layer", "")


def format_rate(checkpoint, dataset_root, fresh_adapter: bool) -> float:
    """Mean format reward of 8 sampled completions per dataset frame (seeded), as `select_action` would decode."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_mobilevla.rewards import REWARD_FUNCTIONS
    from lerobot_mobilevla.rl.grpo import GRPOConfig, generate_groups, score_completions
    from lerobot_mobilevla.rl.policy_bridge import bound_rewards, frames_to_prompt_batch, load_for_grpo

    torch.manual_seed(123)
    policy, pre, _ = load_for_grpo(checkpoint, fresh_adapter=fresh_adapter)
    dataset = LeRobotDataset(REPO_ID, root=dataset_root)
    batch = frames_to_prompt_batch(policy, pre)([dataset[i] for i in range(len(dataset))])
    cfg = GRPOConfig(num_generations=8, samples_per_step=len(dataset), max_completion_length=40, progress=False)
    groups = generate_groups(policy.model, policy.tokenizer, batch, cfg)
    return float(score_completions(bound_rewards(REWARD_FUNCTIONS, ["format"], policy), groups).mean())


@pytest.fixture(scope="module")
def ablation_run(sft_checkpoint, expert_dataset, tmp_path_factory):
    """3 GRPO steps through the CLI with the action reward switched off. -> the output dir."""
    tmp = tmp_path_factory.mktemp("grpo_run")
    done = run_stage_cli(stage_args(sft_checkpoint, expert_dataset, tmp / "grpo", {**GRPO_SMALL, "max_steps": 3},
                                    offline={"rewards": ["movement", "format"]}))
    assert done.returncode == 0, done.stderr[-4000:]
    return tmp / "grpo"


def test_offline_stage_writes_a_checkpoint_that_reloads_acts_and_keeps_the_sft_weights(ablation_run, sft_checkpoint, expert_dataset):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_pre_post_processors
    from peft import PeftModel

    from lerobot_mobilevla.policy.modeling_mobilevla_r1 import MobileVLAR1Policy

    out = ablation_run
    checkpoint = out / "pretrained_model"
    for name in ("config.json", "model.safetensors", "tokenizer.json", "policy_preprocessor.json", "policy_postprocessor.json"):
        assert (checkpoint / name).is_file(), name

    # the log and the summary: every reward logged, the ablated one out of the total
    records = log_records(out)
    assert [r["step"] for r in records] == [1, 2, 3]
    for r in records:
        assert r["reward"] == pytest.approx(r["rewards/movement_reward"] + r["rewards/format_reward"], abs=1e-5)
        assert 0.0 <= r["rewards/action_reward"] <= 1.0
    summary = json.loads((out / "grpo_summary.json").read_text())
    assert summary["steps"] == 3 and summary["rewards_enabled"] == ["movement", "format"]
    assert set(summary["first"]) >= {"rewards/movement_reward", "rewards/action_reward", "rewards/format_reward", "reward"}
    assert summary["wall_s"] > 0 and summary["peak_rss_mib"] > 100
    assert 0 < summary["generation_time_s"] < summary["step_time_s"]

    # reloads with the new adapter (config records it) and drives select_action
    policy = MobileVLAR1Policy.from_pretrained(checkpoint)
    assert policy.config.use_lora and policy.config.lora_r == 16 and policy.config.lora_alpha == 32
    assert isinstance(policy.model.llm, PeftModel)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
    sample = LeRobotDataset(REPO_ID, root=expert_dataset)[4]
    # batched by hand: LeRobot's AddBatchDimension step leaves the (N, 3) point cloud unbatched
    obs = {k: v.unsqueeze(0) for k, v in sample.items() if k.startswith("observation.")} | {"task": [sample["task"]]}
    policy.reset()
    action = post(policy.select_action(pre(obs)))
    assert action.shape == (1, 4) and torch.isfinite(action).all()

    # the SFT weights are untouched: every non-adapter tensor equals the SFT checkpoint's; the adapter moved
    sft, grpo = load_file(sft_checkpoint / "model.safetensors"), load_file(checkpoint / "model.safetensors")
    base = {base_key(k): v for k, v in grpo.items() if "lora_" not in k}
    assert base.keys() == sft.keys()
    for key, value in sft.items():
        torch.testing.assert_close(base[key], value, rtol=0, atol=0, msg=key)
    lora_b = [v for k, v in grpo.items() if "lora_B" in k]
    assert lora_b and any(v.abs().max() > 0 for v in lora_b)  # zero-initialised, trained away from zero


def test_lerobot_eval_runs_the_grpo_checkpoint_in_the_mujoco_world(ablation_run, tmp_path):
    eval_dir = tmp_path / "eval"
    env = cli_env(tmp_path)
    done = subprocess.run(
        [str(Path(sys.executable).parent / "lerobot-eval"), f"--policy.path={ablation_run / 'pretrained_model'}",
         "--policy.device=cpu", "--env.type=mobilevla_quard", "--env.task=go_to", f"--env.image_size={IMAGE_SIZE}",
         f"--env.num_points={NUM_POINTS}", "--env.episode_length=10", "--eval.n_episodes=1", "--eval.batch_size=1",
         f"--output_dir={eval_dir}"], capture_output=True, text=True, timeout=240, env=env)
    assert done.returncode == 0, done.stderr[-4000:]
    info = json.loads((eval_dir / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 1


def test_saved_checkpoint_reloads_with_the_same_logits(sft_checkpoint, expert_dataset, tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_mobilevla.policy.modeling_mobilevla_r1 import MobileVLAR1Policy
    from lerobot_mobilevla.rl.policy_bridge import frames_to_prompt_batch, load_for_grpo, save_checkpoint

    policy, pre, post = load_for_grpo(sft_checkpoint, {"r": 4, "alpha": 8, "dropout": 0.0})
    trainable = [n for n, p in policy.named_parameters() if p.requires_grad]
    assert trainable and all("lora_" in n for n in trainable)
    with torch.no_grad():  # a non-zero adapter, as after training
        for name, param in policy.named_parameters():
            if "lora_B" in name:
                param.normal_(0, 0.05)
    save_checkpoint(policy, pre, post, tmp_path / "pretrained_model")
    reloaded = MobileVLAR1Policy.from_pretrained(tmp_path / "pretrained_model")
    assert reloaded.config.lora_r == 4

    dataset = LeRobotDataset(REPO_ID, root=expert_dataset)
    batch = frames_to_prompt_batch(policy, pre)([dataset[0], dataset[7]])
    policy.eval()
    with torch.no_grad():
        expected = policy.model(**batch.model_inputs).logits
        torch.testing.assert_close(reloaded.model(**batch.model_inputs).logits, expected)
        with policy.model.disable_adapter():
            assert not torch.allclose(policy.model(**batch.model_inputs).logits, expected)


def test_the_new_adapters_init_follows_its_init_seed_and_leaves_the_global_stream_alone(sft_checkpoint):
    from lerobot_mobilevla.rl.policy_bridge import load_for_grpo

    def lora_a(lora: dict) -> dict[str, torch.Tensor]:
        policy, _, _ = load_for_grpo(sft_checkpoint, lora)
        return {n: p.detach().clone() for n, p in policy.named_parameters() if "lora_A" in n}

    torch.manual_seed(123)
    first = lora_a({"init_seed": 7})
    after_first = torch.rand(3)
    torch.manual_seed(123)
    second = lora_a({"init_seed": 7})
    torch.testing.assert_close(torch.rand(3), after_first)  # the caller's stream goes on as without the init
    assert first and first.keys() == second.keys() and all(torch.equal(first[n], second[n]) for n in first)
    other = lora_a({"init_seed": 8})
    assert all(not torch.equal(first[n], other[n]) for n in first)
    # the stage seeds the adapter with the run's seed unless the lora section names one
    assert load_stage_config({"grpo": {"seed": 5}}).lora.settings(5)["init_seed"] == 5
    assert load_stage_config({"grpo": {"seed": 5}, "lora": {"init_seed": 7}}).lora.settings(5)["init_seed"] == 7
    with pytest.raises(ValueError, match="init_seed='7': expected an integer"):
        load_for_grpo(sft_checkpoint, {"init_seed": "7"})


def test_an_sft_adapter_is_merged_and_the_new_adapter_starts_as_the_sft_model(expert_dataset, tmp_path):
    from grpo_stage_helpers import train_sft
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from peft import PeftModel

    from lerobot_mobilevla.policy.modeling_mobilevla_r1 import MobileVLAR1Policy
    from lerobot_mobilevla.rl.policy_bridge import frames_to_prompt_batch, load_for_grpo

    # an SFT run with LoRA (the paper's setting), its adapter trained away from zero
    checkpoint = train_sft(expert_dataset, tmp_path / "sft_lora", steps=2, lr=5e-2, use_lora=True, lora_r=4, lora_alpha=8)
    sft = MobileVLAR1Policy.from_pretrained(checkpoint).eval()
    assert any(p.abs().max() > 0 for n, p in sft.named_parameters() if "lora_B" in n)
    policy, pre, _ = load_for_grpo(checkpoint, {"r": 8, "alpha": 16})
    assert isinstance(policy.model.llm, PeftModel) and policy.config.lora_r == 8
    assert {p.shape[0] for n, p in policy.model.named_parameters() if "lora_A" in n} == {8}  # only the new adapter

    batch = frames_to_prompt_batch(policy, pre)([LeRobotDataset(REPO_ID, root=expert_dataset)[3]])
    policy.eval()
    with torch.no_grad():
        expected = sft.model(**batch.model_inputs).logits
        torch.testing.assert_close(policy.model(**batch.model_inputs).logits, expected, rtol=1e-4, atol=1e-4)
        with policy.model.disable_adapter():  # the reference is the SFT model, its adapter merged in
            torch.testing.assert_close(policy.model(**batch.model_inputs).logits, expected, rtol=1e-4, atol=1e-4)


@pytest.mark.e2e
def test_interrupted_run_resumes_after_its_last_saved_step_and_a_finished_one_is_not_rerun_but_extends(sft_checkpoint, expert_dataset, tmp_path,
                                                                                                   capsys, monkeypatch):
    out = tmp_path / "grpo"
    config = {**GRPO_SMALL, "max_steps": 2, "save_steps": 1}
    assert run_stage_cli(stage_args(sft_checkpoint, expert_dataset, out, config)).returncode == 0
    # pretend the run died after saving step 1 (the log holds a half-finished step 2 as well)
    progress = json.loads((out / "grpo_progress.json").read_text())
    (out / "grpo_progress.json").write_text(json.dumps({**progress, "step": 1}))
    done = run_stage_cli(stage_args(sft_checkpoint, expert_dataset, out, config))
    assert done.returncode == 0, done.stderr[-3000:]
    assert "resuming GRPO after step 1" in done.stdout
    assert [r["step"] for r in log_records(out)] == [1, 2, 2]
    assert json.loads((out / "grpo_summary.json").read_text())["steps"] == 2
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")  # what main sets; the next calls run in this process
    capsys.readouterr()
    stage_main(stage_args(sft_checkpoint, expert_dataset, out, config))  # returns before loading the policy
    assert "already finished" in capsys.readouterr().out
    # a finished run given more steps continues after its last one
    longer = run_stage_cli(stage_args(sft_checkpoint, expert_dataset, out, {**config, "max_steps": 3}))
    assert longer.returncode == 0 and "resuming GRPO after step 2" in longer.stdout, longer.stderr[-3000:]
    assert [r["step"] for r in log_records(out)] == [1, 2, 2, 3]
    # another config in the same directory is refused, naming the file
    other = refusal(stage_main, stage_args(sft_checkpoint, expert_dataset, out, {**config, "beta": 0.1}), capsys)
    assert "grpo_progress.json" in other and "another run" in other


@pytest.mark.parametrize(
    "config, message",
    [
        ({"grpo": {"num_generation": 4}}, "grpo.num_generation: unknown field of GRPOConfig"),
        ({"num_generations": 4}, "num_generations: a GRPO hyper-parameter now lives under 'grpo' (grpo.num_generations)"),
        ({"rewards": ["movement"]}, "'offline.rewards' or 'episodes.rewards'"),
        ({"offline": {"rewards": ["movement", "speed"]}}, "offline.rewards=['movement', 'speed']"),
        ({"offline": {"rewards": ["success"]}}, "expected a non-empty list of ['movement', 'action', 'format']"),
        ({"offline": {"reward_weights": {"speed": 2.0}}}, "offline.reward_weights"),
        ({"mode": "simulated"}, "mode='simulated': expected one of ['offline', 'episodes']"),
        ({"grpo": {"num_generations": 1}}, "num_generations=1"),
        ({"runs_per_round": [2, 2, 2], "rounds": 2}, "runs_per_round=[2, 2, 2]"),
        # removed options: named, with the tag that keeps them
        ({"mode": "visited"}, f"visited mode (GRPO at the policy's own states, labelled by the expert) was removed from the package (measured null or harmful, docs/EXPERIMENTS.md); its code is on the git tag {REMOVED_TAG}"),
        ({"grpo": {"num_iterations": 3}}, "grpo.num_iterations: num_iterations > 1"),
        ({"trainable": "all"}, "trainable: trainable 'all'"),
        ({"online": {"task": "all"}}, "online: the online mode"),
        ({"episodes": {"near_stop_scale_m": 1.0}}, "episodes.near_stop_scale_m: the near_stop reward's length scale"),
        ({"mode": "episodes", "episodes": {"rewards": ["success", "failed_stop"]}}, "episodes.rewards: the failed_stop reward was removed"),
    ],
)
def test_bad_config_is_refused_naming_the_key(config, message):
    with pytest.raises(ValueError) as info:
        load_stage_config(config)
    assert message in str(info.value)
    if "was removed" in message or "num_iterations" in message or "trainable" in message or "online:" in message:
        assert REMOVED_TAG in str(info.value)


def test_the_command_line_and_its_config_file_are_checked_naming_the_option(tmp_path, capsys):
    refused = refusal(stage_main, ["--policy_path=x", "--output_dir=y", "--grpo.num_iterations=3"], capsys)
    assert "--grpo.num_iterations" in refused and REMOVED_TAG in refused
    refused = refusal(stage_main, ["--policy_path=x", "--output_dir=y", "--mode=mixed"], capsys)
    assert "mixed mode" in refused and REMOVED_TAG in refused
    config = tmp_path / "grpo.json"
    config.write_text(json.dumps({"grpo": {"loss_tokens": "answer"}}))
    refused = refusal(stage_main, [f"--config_path={config}", "--policy_path=x", "--output_dir=y"], capsys)
    assert str(config) in refused and "grpo.loss_tokens" in refused and REMOVED_TAG in refused
    assert "--output_dir is required" in refusal(stage_main, ["--policy_path=x"], capsys)


def test_ablation_switches_follow_the_reward_names():
    settings = load_stage_config({"offline": {"rewards": ["action"], "reward_weights": {"format": 0.5}}})
    loop = settings.loop_config()
    assert settings.reward_names == ("movement", "action", "format")
    assert list(loop.reward_switches) == [False, True, False]
    assert list(loop.reward_weights) == [1.0, 1.0, 0.5]
    episodes = load_stage_config({"mode": "episodes", "episodes": {"rewards": ["success", "format"]}})
    assert episodes.reward_names == ("success", "progress", "format")
    assert list(episodes.loop_config().reward_switches) == [True, False, True]


@pytest.mark.e2e
def test_format_reward_rises_on_a_little_sft_trained_checkpoint(sft_checkpoint, expert_dataset, tmp_path):
    out = tmp_path / "grpo"
    config = {"num_generations": 8, "samples_per_step": 4, "max_completion_length": 40, "learning_rate": 2e-3,
              "max_steps": 25, "log_every": 0, "progress": False}
    done = run_stage_cli(stage_args(sft_checkpoint, expert_dataset, out, config, offline={"rewards": ["format"]}))
    assert done.returncode == 0, done.stderr[-3000:]
    before = format_rate(sft_checkpoint, expert_dataset, fresh_adapter=True)  # zero-initialised adapter = SFT
    after = format_rate(out / "pretrained_model", expert_dataset, fresh_adapter=False)
    assert 0.2 < before < 0.8, before  # a learnable starting point
    assert after > before + 0.05, (before, after)


def test_a_policy_with_past_frames_gets_the_datasets_history_offline(expert_dataset, tmp_path):
    from grpo_stage_helpers import train_sft

    from lerobot_mobilevla.rl.policy_bridge import frames_to_prompt_batch, load_for_grpo
    from lerobot_mobilevla.rl.stage import policy_dataset

    checkpoint = train_sft(expert_dataset, tmp_path / "sft", steps=2, num_frames=2, frame_stride=3)
    policy, pre, _ = load_for_grpo(checkpoint)
    dataset = policy_dataset(policy.config, REPO_ID, expert_dataset)
    batch = frames_to_prompt_batch(policy, pre)([dataset[i] for i in (0, 5)])
    frames = batch.model_inputs["pixel_values"]
    assert frames.shape[:2] == (2, 2)
    assert torch.equal(frames[0, 0], frames[0, 1])  # the episode's first frame stands in for the one 3 steps before it
    assert not torch.equal(frames[1, 0], frames[1, 1])  # frame 5 sees frame 2
    assert batch.prompts[0].count("<image>") == 2 * policy.model.config.tokens_per_image
    out = tmp_path / "grpo"
    done = run_stage_cli(stage_args(checkpoint, expert_dataset, out, {**GRPO_SMALL, "max_steps": 1}))
    assert done.returncode == 0, done.stderr[-3000:]
    saved = json.loads((out / "pretrained_model" / "config.json").read_text())
    assert (saved["num_frames"], saved["frame_stride"]) == (2, 3)


@pytest.mark.e2e
def test_rounds_average_same_init_runs_and_the_next_round_starts_from_the_average(sft_checkpoint, expert_dataset, tmp_path,
                                                                                   capsys, monkeypatch):
    out = tmp_path / "soup"
    args = stage_args(sft_checkpoint, expert_dataset, out, {**GRPO_SMALL, "max_steps": 1, "seed": 3},
                      rounds=2, runs_per_round=[2], run_seed_step=10, round_seed_step=100)
    done = run_stage_cli(args)
    assert done.returncode == 0, done.stderr[-4000:]
    record = json.loads((out / "rounds.json").read_text())
    first, second = record["rounds"]
    assert (first["seeds"], second["seeds"]) == ([3, 13], [103, 113])
    assert first["start"] == str(sft_checkpoint) and second["start"] == first["average"] == str(out / "round_1" / "soup")
    assert second["average"] == str(out / "pretrained_model")
    runs = {seed: load_file(out / f"round_{1 + seed // 100}" / f"seed_{seed}" / "pretrained_model" / "model.safetensors")
            for seed in (3, 13, 103, 113)}
    # one adapter init for every run (lora.init_seed defaults to grpo.seed): lora_A starts alike and one step leaves
    # it as it was (lora_B = 0 gives it no gradient); lora_B moved apart (each run samples its own groups)
    lora_a = [key for key in runs[3] if "lora_A" in key]
    assert lora_a and all(torch.equal(runs[3][key], runs[seed][key]) for seed in (13, 103, 113) for key in lora_a)
    assert any(not torch.equal(runs[3][key], runs[13][key]) for key in runs[3] if "lora_B" in key)
    # round 2's runs start from round 1's average: their base weights are the soup's
    soup = load_file(out / "round_1" / "soup" / "model.safetensors")
    for seed in (103, 113):
        base = {base_key(k): v for k, v in runs[seed].items() if "lora_" not in k}
        assert base.keys() == soup.keys() and all(torch.equal(base[k], soup[k]) for k in soup)
    assert not all(torch.equal(soup[k], v) for k, v in load_file(sft_checkpoint / "model.safetensors").items())
    final = json.loads((out / "pretrained_model" / "weight_average.json").read_text())
    assert final["checkpoints"] == [str(out / "round_2" / f"seed_{s}" / "pretrained_model") for s in (103, 113)]
    # resumable: nothing finished is redone; an average interrupted before its record is made again
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    (out / "pretrained_model" / "weight_average.json").unlink()
    capsys.readouterr()
    stage_main(args)
    said = capsys.readouterr().out
    assert said.count("already finished") == 4 and "averaged 2 runs" in said and said.count("averaged") == 1, said
    assert (out / "pretrained_model" / "weight_average.json").is_file()
