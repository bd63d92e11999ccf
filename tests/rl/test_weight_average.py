"""Weight averaging of GRPO checkpoints (`lerobot_mobilevla.rl.weight_average`): real LoRA checkpoints of a tiny
SFT model trained on MuJoCo expert frames, the soup's weights against W_0 + scaling * B @ A computed from the
files themselves, its loss against its sources', the CLI's main, and its refusals."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest
import torch
from cli_env import refusal, run_main
from grpo_stage_helpers import REPO_ID, train_sft, write_expert_dataset
from safetensors.torch import load_file

Q_PROJ = "model.llm.model.layers.0.self_attn.q_proj.weight"
Q_PROJ_LORA = "model.llm.base_model.model.model.layers.0.self_attn.q_proj"


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    """(dataset root, SFT dir, two GRPO-layout dirs whose new adapters hold different random weights)."""
    from lerobot_mobilevla.rl.policy_bridge import load_for_grpo, save_checkpoint

    tmp = tmp_path_factory.mktemp("soup")
    data = write_expert_dataset(tmp / "data", seeds=(0,), frames=6)
    sft = train_sft(data, tmp / "sft", steps=2)
    runs = []
    for seed in (1, 2):
        policy, pre, post = load_for_grpo(sft)
        torch.manual_seed(seed)
        with torch.no_grad():
            for name, weight in policy.named_parameters():
                if "lora_" in name:
                    weight.copy_(0.05 * torch.randn_like(weight))
        runs.append(save_checkpoint(policy, pre, post, tmp / f"grpo_{seed}"))
    return data, sft, runs


def run_cli(args: list[str]) -> subprocess.CompletedProcess:
    """`python -m lerobot_mobilevla.rl.weight_average ARGS`'s main, in this process (`cli_env.run_main`)."""
    from lerobot_mobilevla.rl.weight_average import main

    return run_main(main, args, "lerobot_mobilevla.rl.weight_average")


def merged_from_files(checkpoint: Path, prefix: str) -> torch.Tensor:
    """W_0 + (alpha / r) * B @ A of one LoRA layer, read from the checkpoint's own files."""
    weights = load_file(checkpoint / "model.safetensors")
    config = json.loads((checkpoint / "config.json").read_text())
    scaling = config["lora_alpha"] / config["lora_r"]
    return weights[f"{prefix}.base_layer.weight"] + scaling * weights[f"{prefix}.lora_B.default.weight"] @ weights[f"{prefix}.lora_A.default.weight"]


def batch_loss(policy_dir: Path, data: Path) -> float:
    """The policy's training loss (eval mode, no dropout) on the first 6 frames of the dataset."""
    from lerobot.utils.collate import lerobot_collate_fn

    from lerobot_mobilevla.rl.policy_bridge import load_checkpoint
    from lerobot_mobilevla.rl.stage import policy_dataset

    policy, pre, _ = load_checkpoint(policy_dir, device="cpu")
    policy.eval()
    dataset = policy_dataset(policy.config, REPO_ID, data)
    with torch.no_grad():
        loss, _ = policy.forward(pre(lerobot_collate_fn([dataset[i] for i in range(6)])))
    return float(loss)


def test_the_soup_is_the_sft_weight_plus_the_mean_of_the_runs_lora_changes(checkpoints, tmp_path):
    from lerobot_mobilevla.rl.weight_average import RECORD, average_checkpoints

    _, sft, (first, second) = checkpoints
    soup = average_checkpoints([first, second], tmp_path / "soup")
    weights = load_file(soup / "model.safetensors")
    expected = (merged_from_files(first, Q_PROJ_LORA) + merged_from_files(second, Q_PROJ_LORA)) / 2
    torch.testing.assert_close(weights[Q_PROJ], expected, rtol=1e-5, atol=1e-6)
    sft_weights = load_file(sft / "model.safetensors")
    assert not torch.allclose(weights[Q_PROJ], sft_weights[Q_PROJ])  # the runs' changes are in it
    assert set(weights) == set(sft_weights)  # the SFT layout: no adapter left
    for name in sft_weights:  # what the adapter runs did not train is the SFT's
        if not name.startswith("model.llm."):
            torch.testing.assert_close(weights[name], sft_weights[name])
    assert json.loads((soup / "config.json").read_text())["use_lora"] is False
    record = json.loads((soup / RECORD).read_text())
    assert record["checkpoints"] == [str(first), str(second)] and record["weights"] == [0.5, 0.5]

    one_sided = average_checkpoints([first, second], tmp_path / "one_sided", weights=[3.0, 0.0])
    torch.testing.assert_close(load_file(one_sided / "model.safetensors")[Q_PROJ], merged_from_files(first, Q_PROJ_LORA),
                               rtol=1e-5, atol=1e-6)


def test_a_checkpoint_saved_before_a_config_field_was_added_averages_with_the_fields_default(checkpoints, tmp_path):
    from lerobot_mobilevla.rl.weight_average import RECORD, average_checkpoints

    _, _, (first, second) = checkpoints
    soup_dir = average_checkpoints([first, second], tmp_path / "soup")
    record = json.loads((soup_dir / RECORD).read_text())
    assert record["checkpoints"] == [str(first), str(second)] and record["weights"] == [0.5, 0.5]
    older = tmp_path / "older"  # saved before a config field was added: it takes the field's default
    shutil.copytree(second, older)
    config = json.loads((older / "config.json").read_text())
    del config["answer_retries"]
    (older / "config.json").write_text(json.dumps(config))
    again = load_file(average_checkpoints([first, older], tmp_path / "again") / "model.safetensors")
    torch.testing.assert_close(again[Q_PROJ], load_file(soup_dir / "model.safetensors")[Q_PROJ], rtol=1e-5, atol=1e-6)


def test_cli_soup_of_a_checkpoint_with_itself_keeps_its_loss_and_reloads(checkpoints, tmp_path):
    data, _, (first, _) = checkpoints
    done = run_cli(["--checkpoint", str(first), "--checkpoint", str(first), "--out", str(tmp_path / "soup")])
    assert done.returncode == 0, done.stderr[-3000:]
    assert "averaged 2 checkpoints" in done.stdout
    assert batch_loss(tmp_path / "soup", data) == pytest.approx(batch_loss(first, data), rel=1e-4)


def refused(args: list[str], capsys) -> str:
    """The CLI's `main` (argparse as the command runs it) on a bad call -> its error text."""
    from lerobot_mobilevla.rl.weight_average import main

    return refusal(main, args, capsys)


def test_cli_refuses_other_models_and_a_used_output_directory_naming_them(checkpoints, tmp_path, capsys):
    _, sft, (first, second) = checkpoints
    other = tmp_path / "other"
    shutil.copytree(second, other)
    config = json.loads((other / "config.json").read_text())
    assert "temperature" in config
    config["temperature"] = 1.3
    (other / "config.json").write_text(json.dumps(config))
    error = refused(["--checkpoint", str(first), "--checkpoint", str(other), "--out", str(tmp_path / "a")], capsys)
    assert f"{other / 'config.json'}: field 'temperature' is 1.3" in error
    assert not (tmp_path / "a").exists()

    used = tmp_path / "used"
    used.mkdir()
    (used / "notes.txt").write_text("kept")
    error = refused(["--checkpoint", str(first), "--checkpoint", str(second), "--out", str(used)], capsys)
    assert f"{used}: already holds files" in error
    assert (used / "notes.txt").read_text() == "kept"

    error = refused(["--checkpoint", str(first), "--checkpoint", str(tmp_path), "--out", str(tmp_path / "b")], capsys)
    assert f"{tmp_path}: not a pretrained_model directory (no config.json)" in error
    error = refused(["--checkpoint", str(first), "--checkpoint", str(second), "--weight", "1", "--out", str(tmp_path / "c")],
                    capsys)
    assert "1 weights for 2 checkpoints" in error
    error = refused(["--checkpoint", str(first), "--checkpoint", str(sft), "--weight", "1", "--weight", "nan",
                     "--out", str(tmp_path / "d")], capsys)
    assert "expected finite values >= 0" in error
    assert not any((tmp_path / name).exists() for name in "abcd")
