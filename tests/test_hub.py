"""The model card pushed with `train.py --push-to-hub` states the data, the stages as run and the results."""

import json

from lerobot_mobilevla.hub import UPLOAD_PATTERNS, model_card


def test_model_card_states_data_stages_and_results(tmp_path):
    checkpoint = tmp_path / "grpo" / "pretrained_model"
    checkpoint.mkdir(parents=True)
    (checkpoint / "config.json").write_text(json.dumps({"type": "mobilevla_r1", "preset": "tiny", "use_lora": True,
                                                        "num_frames": 1, "actions": ["move", "stop"]}))
    (checkpoint / "train_config.json").write_text(json.dumps({"dataset": {"repo_id": "local/tiny_sim", "root": "outputs/tiny/data"}}))
    for stage, record in {"sft/step/stage": {"steps": 300, "recipe": "mobilevla_cot_step", "wall_s": 61.0},
                          "grpo/stage": {"wall_s": 95.0}}.items():
        (tmp_path / stage).mkdir(parents=True)
        (tmp_path / stage / "stage_done.json").write_text(json.dumps(record))
    (tmp_path / "eval").mkdir()
    (tmp_path / "eval" / "results.md").write_text("| policy | Avg |\n|---|---|\n| grpo | 0.25 |\n")

    card = model_card(checkpoint, tmp_path, "user/mobilevla-r1-tiny")
    assert card.startswith("---\nlibrary_name: lerobot")
    assert "# user/mobilevla-r1-tiny" in card and "lerobot-eval --policy.path=user/mobilevla-r1-tiny" in card
    assert "`local/tiny_sim`" in card and "preset: `tiny`" in card
    assert "`sft/step`: steps=300, recipe=mobilevla_cot_step, wall_s=61.0" in card and "`grpo`: wall_s=95.0" in card
    assert "| grpo | 0.25 |" in card and "not QUARD or R2R-CE numbers" in card
    assert "*.safetensors" in UPLOAD_PATTERNS and "*.json" in UPLOAD_PATTERNS
