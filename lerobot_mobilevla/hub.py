"""Push a trained checkpoint to the Hugging Face Hub with a model card stating data, stages and results.

`train.py --push-to-hub user/repo` calls :func:`push_checkpoint`. The upload keeps LeRobot's own file
patterns (`*.safetensors, *.json, *.yaml, *.md`), which is everything a `pretrained_model/` of ours needs
(the tokenizer's chat template is saved inside `tokenizer_config.json`).
"""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path

UPLOAD_PATTERNS = ["*.safetensors", "*.json", "*.yaml", "*.md"]


def stage_records(run_dir: Path) -> list[tuple[str, dict]]:
    """The finished stages of a `train.py` run, in the order they finished -> [(name, its stage_done.json record)],
    names as "data", "sft/<phase>", "grpo", "baselines/<name>", "eval"."""
    records = []
    for marker in sorted(run_dir.rglob("stage_done.json"), key=lambda path: path.stat().st_mtime):
        name = str(marker.parent.relative_to(run_dir)).removesuffix("/stage").removesuffix("_stage")
        records.append((name, json.loads(marker.read_text())))
    return records


def model_card(checkpoint: Path, run_dir: Path, repo_id: str) -> str:
    """Markdown model card: what the checkpoint is, its data, its training stages and measured results."""
    config = json.loads((checkpoint / "config.json").read_text())
    train_cfg_path = checkpoint / "train_config.json"
    dataset = json.loads(train_cfg_path.read_text()).get("dataset", {}) if train_cfg_path.is_file() else {}
    lines = [
        "---", "library_name: lerobot", "tags: [lerobot, robotics, vla, quadruped, mobilevla_r1]", "---", "",
        f"# {repo_id}", "",
        "A MobileVLA-R1 policy (LeRobot plugin `lerobot_policy_mobilevla_r1`): reads RGB, depth, points and an",
        "instruction, answers `<think>...</think><answer>{\"velocity\": [vx, vy, wz], \"action\": ...}</answer>`.", "",
        "```bash", "pip install lerobot_policy_mobilevla_r1", f"lerobot-eval --policy.path={repo_id} --env.type=mobilevla_quard --env.task=go_to", "```", "",
        "## Model", "",
        f"- preset: `{config.get('preset')}`; LoRA: {config.get('use_lora')}; frames: {config.get('num_frames')}",
        f"- actions: {', '.join(config.get('actions', []))}", "",
        "## Data", "",
        f"- dataset: `{dataset.get('repo_id', 'see stages')}`" + (f" (root `{dataset['root']}`)" if dataset.get("root") else ""), "",
        "## Training stages (as run)", "",
    ]
    for name, record in stage_records(run_dir):
        details = ", ".join(f"{k}={v}" for k, v in record.items() if k not in ("checkpoint",))
        lines.append(f"- `{name}`: {details}")
    results = run_dir / "eval" / "results.md"
    lines += ["", "## Results (our MuJoCo world; not QUARD or R2R-CE numbers)", ""]
    lines.append(results.read_text() if results.is_file() else "Not evaluated in this run.")
    return "\n".join(lines) + "\n"


def push_checkpoint(checkpoint: Path, repo_id: str, run_dir: Path, private: bool | None = None) -> str:
    """Upload `checkpoint` (a `pretrained_model/` dir) with a model card; returns the commit URL."""
    from huggingface_hub import HfApi

    api = HfApi()
    api.create_repo(repo_id, repo_type="model", exist_ok=True, private=private)
    with tempfile.TemporaryDirectory() as tmp:
        staged = Path(tmp) / "model"
        shutil.copytree(checkpoint, staged)
        (staged / "README.md").write_text(model_card(checkpoint, run_dir, repo_id))
        info = api.upload_folder(repo_id=repo_id, folder_path=staged, allow_patterns=UPLOAD_PATTERNS,
                                 commit_message="Upload MobileVLA-R1 policy")
    return str(info)
