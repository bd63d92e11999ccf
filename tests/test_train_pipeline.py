"""train.py end to end on a micro preset, the way `make demo` runs it: expert data, the two SFT phases
through the real lerobot-train, GRPO, LeRobot's ACT on the RGB-only copy of the data, eval.py through the
real lerobot-eval; then a second call that finds every stage finished, trains nothing again and pushes the
final checkpoint (`--push-to-hub`, to a minimal Hub on 127.0.0.1), which a user elsewhere loads back by repo id;
then a phase cut off after its first checkpoint resumes from it through lerobot-train's own --resume."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from cli_env import cli_env
from safetensors.torch import load_file

ROOT = Path(__file__).resolve().parent.parent

MICRO_PRESET = {
    "name": "micro",
    # the perturbation keys reach the generator as its flags (its meta records them)
    "data": {"generate": {"task": "go_to,crawl", "episodes": 1, "seed": 0, "image_size": 32, "perturb_rate": 0.05,
                          "perturb_max_wz": 1.2}},
    # the goal loss on: its targets reach the policy through lerobot-train by frame index
    "policy": {"type": "mobilevla_r1", "preset": "tiny", "device": "cpu", "goal_loss_weight": 0.5},
    "sft": {"batch_size": 2, "log_freq": 1, "save_freq": 1, "phases": [
        {"name": "reasoning", "recipe": "mobilevla_cot_reasoning", "steps": 2},
        {"name": "step", "recipe": "mobilevla_cot_step", "steps": 2},
    ]},
    "grpo": {"mode": "offline", "grpo": {"max_steps": 2, "num_generations": 2, "samples_per_step": 1,
                                         "max_completion_length": 12, "save_steps": 1, "learning_rate": 1e-4}},
    # the baseline's own step count (a preset matching CPU time rather than steps) overrides SFT's 2 + 2
    "baselines": {"act": {"type": "act", "device": "cpu", "pretrained_backbone_weights": "null", "chunk_size": 5,
                          "n_action_steps": 5, "steps": 1}},
    "eval": {"episodes": 1, "vln_episodes": 0, "tasks": "go_to", "episode_length": 5, "videos": 0},
}


PUSHED_REPO = "someone/mobilevla-r1-micro"
LOAD_BACK = """
import json, sys, torch
from lerobot.policies.factory import make_pre_post_processors
from lerobot_mobilevla.policy.modeling_mobilevla_r1 import MobileVLAR1Policy
policy = MobileVLAR1Policy.from_pretrained(sys.argv[1])  # a repo id: config, weights, tokenizer from the Hub
pre, post = make_pre_post_processors(policy.config, pretrained_path=sys.argv[1])
torch.save({"state": policy.state_dict(), "vocab": policy.tokenizer.get_vocab(), "pre_steps": len(pre.steps)}, sys.argv[2])
"""


def run_train(preset: Path, out: Path, tmp_path: Path, *extra: str, env: dict | None = None) -> subprocess.CompletedProcess:
    env = {**cli_env(tmp_path), **(env or {})}
    done = subprocess.run([sys.executable, str(ROOT / "train.py"), "--config", str(preset), "--output-dir", str(out), *extra],
                          capture_output=True, text=True, timeout=900, env=env, cwd=ROOT)
    assert done.returncode == 0, f"train.py failed:\n{done.stdout[-4000:]}\n{done.stderr[-3000:]}"
    return done


@pytest.mark.e2e
def test_train_py_runs_both_stages_and_eval_then_resumes_without_retraining_and_pushes(tmp_path, local_hub):
    preset = tmp_path / "micro.json"
    preset.write_text(json.dumps(MICRO_PRESET))
    out = tmp_path / "out"
    first = run_train(preset, out, tmp_path, "--wandb", env={"WANDB_MODE": "offline"})

    for stage in ("data_stage", "sft/reasoning/stage", "sft/step/stage", "grpo/stage", "data_rgb_stage",
                  "baselines/act/stage", "eval_stage"):
        assert (out / stage / "stage_done.json").is_file(), stage
    rgb, data = (json.loads((out / name / "meta" / "info.json").read_text()) for name in ("data_rgb", "data"))
    assert {k for k in rgb["features"] if k.startswith("observation.")} == {"observation.images.rgb", "observation.state"}
    assert rgb["total_frames"] == data["total_frames"]  # ACT's copy: the same frames without depth and points
    generator = json.loads((out / "data" / "meta" / "mobilevla_generator.json").read_text())
    assert (generator["tasks"], generator["image_size"]) == (["go_to", "crawl"], 32)
    assert generator["perturbation"] == {"rate": 0.05, "max_wz": 1.2, "min_steps": 5, "max_steps": 15}
    step = json.loads((out / "sft" / "step" / "stage" / "stage_done.json").read_text())
    assert step["recipe"] == "mobilevla_cot_step" and step["steps"] == 2
    for stage in ("sft/step/stage", "grpo/stage", "eval_stage"):  # each stage's own peak memory (a torch process)
        assert json.loads((out / stage / "stage_done.json").read_text())["peak_rss_mb"] > 100, stage
    table = first.stdout[first.stdout.index("| stage | wall (s) | peak RSS (MiB) |"):]
    assert table.index("| data |") < table.index("| sft/reasoning |") < table.index("| sft/step |") < table.index("| eval |")
    # phase 2 starts from phase 1's checkpoint (the paper's cold start order)
    assert f"--policy.path={out / 'sft' / 'reasoning' / 'checkpoints' / 'last' / 'pretrained_model'}" in first.stdout
    assert "goal_loss:" in first.stdout  # lerobot-train's log line carries the auxiliary loss
    for stage in ("sft/reasoning", "sft/step", "grpo"):  # --wandb reaches both stages (offline runs on disk)
        assert list((out / stage / "wandb").glob("offline-run-*/*.wandb")), stage
    grpo = out / "grpo" / "pretrained_model"
    assert (grpo / "config.json").is_file() and (grpo / "model.safetensors").is_file()
    summary = json.loads((out / "grpo" / "grpo_summary.json").read_text())
    assert summary["steps"] == 2
    results = (out / "eval" / "results.md").read_text()
    assert "| sft |" in results and "| grpo |" in results and "| act |" in results and "| expert |" in results
    act = json.loads((out / "baselines" / "act" / "stage" / "stage_done.json").read_text())
    act_config = json.loads((Path(act["checkpoint"]) / "train_config.json").read_text())
    assert act["steps"] == 1 and act_config["steps"] == 1 and act_config["policy"]["type"] == "act"
    assert "observation.images.rgb" in json.loads((Path(act["checkpoint"]) / "config.json").read_text())["input_features"]
    assert "model output: <think>" in first.stdout or "model output:" in first.stdout  # decisions shown at the end

    hub_env = local_hub.client_env(tmp_path / "hf_home")
    second = run_train(preset, out, tmp_path, "--push-to-hub", PUSHED_REPO, env=hub_env)
    assert "lerobot-train" not in second.stdout and "lerobot_mobilevla.rl.stage" not in second.stdout
    assert "final checkpoint" in second.stdout

    pushed = local_hub.files("model", PUSHED_REPO)
    for name in ("config.json", "model.safetensors", "tokenizer.json", "tokenizer_config.json", "policy_preprocessor.json"):
        assert pushed[name] == (grpo / name).read_bytes(), name
    card = pushed["README.md"].decode()
    assert f"# {PUSHED_REPO}" in card and "recipe=mobilevla_cot_step, steps=2" in card and results in card
    loaded = subprocess.run([sys.executable, "-c", LOAD_BACK, PUSHED_REPO, str(tmp_path / "pulled.pt")], capture_output=True,
                            text=True, timeout=240, env={**cli_env(tmp_path), **hub_env}, cwd=tmp_path)
    assert loaded.returncode == 0, loaded.stderr[-3000:]
    pulled = torch.load(tmp_path / "pulled.pt")
    saved = load_file(grpo / "model.safetensors")
    assert saved and saved.keys() <= pulled["state"].keys()
    assert all(torch.equal(pulled["state"][key], value) for key, value in saved.items())
    tokenizer = json.loads((grpo / "tokenizer.json").read_text())
    assert pulled["vocab"] == {**tokenizer["model"]["vocab"], **{t["content"]: t["id"] for t in tokenizer["added_tokens"]}}
    assert pulled["pre_steps"] == len(json.loads((grpo / "policy_preprocessor.json").read_text())["steps"])

    # a phase killed after its first checkpoint (sft.save_freq 1: one a step) goes on from it, not from step 0
    step_dir = out / "sft" / "step"
    assert sorted(path.name for path in (step_dir / "checkpoints").iterdir()) == ["000001", "000002", "last"]
    (step_dir / "stage" / "stage_done.json").unlink()
    shutil.rmtree(step_dir / "checkpoints" / "000002")
    last = step_dir / "checkpoints" / "last"
    last.unlink()
    last.symlink_to("000001")
    third = run_train(preset, out, tmp_path, "--skip-grpo", "--skip-eval")
    commands = [line for line in third.stdout.splitlines() if line.startswith("$ ")]  # train.py's `run` prints each
    assert len(commands) == 1 and commands[0].endswith(f"--config_path={last / 'pretrained_model' / 'train_config.json'} --resume=true")
    assert json.loads((last / "training_state" / "training_step.json").read_text())["step"] == 2
    assert (step_dir / "stage" / "stage_done.json").is_file()


TOUCH_MB = 'import sys; n = int(sys.argv[1]) * 2**20; b = bytearray(n); b[::4096] = bytes([1]) * len(range(0, n, 4096))'


def test_run_records_the_peak_memory_of_the_stage_process_and_of_the_processes_it_waited_for(tmp_path):
    sys.path.insert(0, str(ROOT))
    import train

    small = train.run([sys.executable, "-c", TOUCH_MB, "10"], tmp_path / "small.log")
    large = train.run([sys.executable, "-c", TOUCH_MB, "400"], tmp_path / "large.log")
    nested = train.run([sys.executable, "-c", f"import subprocess, sys; subprocess.run([sys.executable, '-c', {TOUCH_MB!r}, '400'], check=True)"],
                       tmp_path / "nested.log")  # as eval.py waits for its lerobot-eval runs
    assert small["peak_rss_mb"] < 200 and large["peak_rss_mb"] >= 400 and nested["peak_rss_mb"] >= 400
    assert all(usage["wall_s"] > 0 for usage in (small, large, nested))
    with pytest.raises(SystemExit, match="exit code 3; full log"):
        train.run([sys.executable, "-c", "raise SystemExit(3)"], tmp_path / "fail.log")
