"""Push to the Hugging Face Hub (or the Hub `HF_ENDPOINT` names): a trained checkpoint with a model card stating
data, stages and results, and a LeRobotDataset with LeRobot's card and version tag.

`train.py --push-to-hub user/repo` calls :func:`push_checkpoint`. The upload keeps LeRobot's own file
patterns (`*.safetensors, *.json, *.yaml, *.md`), which is everything a `pretrained_model/` of ours needs
(the tokenizer's chat template is saved inside `tokenizer_config.json`).

`python -m dataset_converters ... --push-to-hub` and `generate_dataset --push-to-hub` call :func:`push_dataset`:
what `LeRobotDataset.push_to_hub` uploads (the files, LeRobot's dataset card, the codebase-version tag its
loader reads by), without the card check `huggingface_hub.RepoCard.push_to_hub` sends to
https://huggingface.co whatever `HF_ENDPOINT` says (so a push to another Hub works, and can be tested locally).
"""

from __future__ import annotations

import contextlib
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


def push_dataset(root: str | Path, repo_id: str, ignore_patterns: list[str] | None = None, private: bool | None = None) -> str:
    """Upload the LeRobotDataset at `root` as dataset repo `repo_id` (its files but those matching
    `ignore_patterns`, `huggingface_hub`'s fnmatch patterns relative to `root`, default `["images/**"]`), then
    LeRobot's card as README.md (two commits, as LeRobot's own push), and tag the last with LeRobot's codebase
    version, moving the tag if the repo had one -> the commit URL."""
    from huggingface_hub import HfApi
    from huggingface_hub.errors import RevisionNotFoundError
    from lerobot.datasets.dataset_metadata import CODEBASE_VERSION, LeRobotDatasetMetadata
    from lerobot.datasets.utils import create_lerobot_dataset_card

    meta = LeRobotDatasetMetadata(repo_id, root=root)
    api = HfApi()
    api.create_repo(repo_id, repo_type="dataset", exist_ok=True, private=private)
    api.upload_folder(repo_id=repo_id, folder_path=root, repo_type="dataset", commit_message="Upload LeRobotDataset",
                      ignore_patterns=["images/**"] if ignore_patterns is None else ignore_patterns)
    card = str(create_lerobot_dataset_card(dataset_info=meta.info, repo_id=repo_id))
    info = api.upload_file(path_or_fileobj=card.encode(), path_in_repo="README.md", repo_id=repo_id, repo_type="dataset",
                           commit_message="Dataset card")
    with contextlib.suppress(RevisionNotFoundError):
        api.delete_tag(repo_id, tag=CODEBASE_VERSION, repo_type="dataset")
    api.create_tag(repo_id, tag=CODEBASE_VERSION, revision=info.oid, repo_type="dataset")
    return str(info)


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
