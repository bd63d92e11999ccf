"""`--policy.preset=paper` for real on a miniature checkpoint in NaVILA's exact layout: `lerobot-train` (SFT
steps, the load report beside the checkpoint, a LoRA checkpoint without the base weights), the GRPO stage,
the checkpoint reloaded from base + adapter driving `select_action`, and `lerobot-eval` one episode."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from cli_env import cli_env
from rl.grpo_stage_helpers import REPO_ID, write_expert_dataset

BIN = Path(sys.executable).parent
# Our point encoder at a CPU size (ours, trained from scratch; NaVILA and Depth Anything fix everything else).
SMALL_POINTS = json.dumps({"num_points": 64, "points": {"hidden_size": 32, "num_layers": 1, "patch_size": 32}, "tokens_per_points": 8})


def run(args: list[str], tmp_path, timeout: int = 300) -> subprocess.CompletedProcess:
    done = subprocess.run(args, capture_output=True, text=True, timeout=timeout, env=cli_env(tmp_path))
    assert done.returncode == 0, (done.stdout[-2000:], done.stderr[-4000:])
    return done


@pytest.mark.e2e
def test_paper_preset_trains_grpo_reloads_and_evaluates_on_a_mini_navila(mini_checkpoints, tmp_path):
    from safetensors import safe_open

    navila, depth = mini_checkpoints
    data = write_expert_dataset(tmp_path / "data", seeds=(0,), frames=5)
    out = tmp_path / "sft"
    done = run([str(BIN / "lerobot-train"), "--policy.type=mobilevla_r1", "--policy.preset=paper",
                f"--policy.navila_path={navila}", f"--policy.depth_model_path={depth}", "--policy.device=cpu",
                "--policy.use_amp=false", "--policy.push_to_hub=false", "--policy.gradient_checkpointing=true",
                f"--policy.model_overrides={SMALL_POINTS}", f"--dataset.repo_id={REPO_ID}", f"--dataset.root={data}",
                f"--output_dir={out}", "--steps=2", "--batch_size=2", "--log_freq=1", "--save_freq=2", "--num_workers=0",
                "--wandb.enable=false"], tmp_path)
    assert len(re.findall(r"step:\d+ .*?loss:([0-9.]+)", done.stdout + done.stderr)) == 2
    checkpoint = out / "checkpoints" / "last" / "pretrained_model"
    report = json.loads((checkpoint / "navila_load_report.json").read_text())
    assert set(report["sources"]) == {"llm", "vision_tower", "mm_projector", "depth"}
    for name, entry in report["sources"].items():
        assert entry["missing"] == [] and entry["mismatched"] == [] and entry["loaded"], name
    assert all(k.startswith(("neck.", "head.")) for k in report["sources"]["depth"]["unused"])
    assert set(report["new"]) == {"depth_projector", "point_encoder", "point_projector"}
    config = json.loads((checkpoint / "config.json").read_text())
    assert (config["checkpoint_weights"], config["dtype"], config["prompt_recipe"], config["num_frames"]) == (
        "trainable", "bfloat16", "navila", 8)
    assert config["model"]["projector_type"] == "mlp_downsample" and config["model"]["tokens_per_image"] == 9  # 5x5 -> 3x3
    with safe_open(str(checkpoint / "model.safetensors"), "pt") as f:
        saved = set(f.keys())
    llm_saved = {k for k in saved if k.startswith("model.llm.")}
    assert llm_saved and all("lora_" in k or "trainable_tokens_delta" in k for k in llm_saved)  # no base weights
    assert not any(k.startswith(("model.vision_tower.", "model.depth_tower.")) for k in saved)
    assert any(k.startswith("model.mm_projector.layers.2.") for k in saved)

    grpo = tmp_path / "grpo"
    settings = {"max_steps": 1, "num_generations": 2, "samples_per_step": 1, "max_completion_length": 6,
                "micro_batch_size": 1, "progress": False, "log_every": 0}
    run([sys.executable, "-m", "lerobot_mobilevla.rl.stage", f"--policy_path={checkpoint}", f"--offline.dataset_root={data}",
         f"--offline.repo_id={REPO_ID}", f"--output_dir={grpo}", *(f"--grpo.{key}={value}" for key, value in settings.items())],
        tmp_path)
    records = [json.loads(line) for line in (grpo / "grpo_log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records] == [1] and (grpo / "pretrained_model" / "model.safetensors").is_file()

    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_mobilevla.policy.modeling_mobilevla_r1 import MobileVLAR1Policy

    policy = MobileVLAR1Policy.from_pretrained(checkpoint)  # the base from navila_path + the saved adapter
    with safe_open(str(checkpoint / "model.safetensors"), "pt") as f:
        name = next(k for k in sorted(saved) if "lora_B" in k)
        torch.testing.assert_close(policy.state_dict()[name], f.get_tensor(name))
    mc = policy.model.config
    llm = policy.model.llm.get_base_model()
    assert llm.config._attn_implementation == "sdpa" and llm.is_gradient_checkpointing
    assert policy.model.vision_tower.vision_tower.config._attn_implementation == "sdpa"
    assert llm.model.layers[0].mlp.up_proj.base_layer.weight.dtype == torch.bfloat16  # the frozen base in bf16
    assert llm.model.layers[0].mlp.up_proj.lora_A.default.weight.dtype == torch.float32  # adapters train in fp32
    ids = policy.tokenizer(policy.prompt_text("go to the red cube"), add_special_tokens=False).input_ids
    assert ids.count(mc.image_token_id) == 8 * 9 and ids.count(mc.depth_token_id) == mc.tokens_per_depth
    assert ids.count(mc.points_token_id) == 8 and policy.tokenizer.convert_tokens_to_ids("<image>") == mc.image_token_id
    assert set(mc.new_token_ids) >= {mc.image_token_id, mc.depth_token_id, mc.points_token_id}
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
    sample = LeRobotDataset(REPO_ID, root=data)[2]
    obs = {k: v for k, v in sample.items() if k.startswith("observation.")}
    policy.config.max_new_tokens = 6
    policy.reset()
    action = post(policy.select_action({**pre(obs), "task": [sample["task"]]}))
    assert action.shape == (1, 4) and torch.isfinite(action).all() and len(policy.last_reasoning) == 1

    evaluation = tmp_path / "eval"
    run([str(BIN / "lerobot-eval"), f"--policy.path={grpo / 'pretrained_model'}", "--env.type=mobilevla_quard",
         "--env.task=go_to", "--env.image_size=32", "--env.num_points=64", "--env.episode_length=2", "--eval.n_episodes=1",
         "--eval.batch_size=1", "--policy.device=cpu", "--policy.max_new_tokens=6", f"--output_dir={evaluation}"], tmp_path)
    assert json.loads((evaluation / "eval_info.json").read_text())["overall"]["n_episodes"] == 1
