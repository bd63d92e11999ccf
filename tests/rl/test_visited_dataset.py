"""The policy-driven dataset (DAgger's aggregation step): the policy's own MuJoCo episodes written as a real
LeRobotDataset, every frame labelled by the scripted expert with a CoT that states the true goal geometry;
resumable, refused when the settings change, and trainable by `lerobot-train` from the checkpoint."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from cli_env import cli_env, refusal
from grpo_stage_helpers import expert_dataset, sft_checkpoint  # noqa: F401

REPO = "local/visited_dataset_test"


def run_generator(args: list[str], tmp_path: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "lerobot_mobilevla.rl.visited_dataset", *args], capture_output=True,
                          text=True, env=cli_env(tmp_path), timeout=400)


@pytest.mark.e2e
def test_policy_episodes_are_written_with_the_experts_labels_and_true_geometry(sft_checkpoint, tmp_path, capsys):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_mobilevla.cot import verify_completion
    from lerobot_mobilevla.envs import MobileVLAEnv, expert_rollout
    from lerobot_mobilevla.envs.cot_text import stated_goal

    root = tmp_path / "dagger"
    args = [f"--policy-path={sft_checkpoint}", f"--root={root}", f"--repo-id={REPO}", "--task=go_to",
            "--episodes=1", "--slots=1", "--seed=7", "--hold-steps=3", "--max-decisions=8"]  # greedy: it runs on
    done = run_generator(args, tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "this run ran 1 policy episodes" in done.stdout and "wrote 1 of them" in done.stdout

    ds = LeRobotDataset(REPO, root=root)
    assert ds.num_episodes == 1 and ds.meta.features["action"]["names"] == ["x.vel", "y.vel", "theta.vel", "action_id.pos"]
    first = [ds[i] for i in range(ds.meta.episodes[0]["length"])]
    assert first[0]["task"].startswith("go to the")
    # frame 0 is the episode's start: the label is the expert's own first command, the image its first frame
    env = MobileVLAEnv(task="go_to", image_size=32, num_points=64)
    expert_first = next(expert_rollout(env, 7))
    env.close()
    np.testing.assert_allclose(first[0]["action"].numpy(), expert_first.action, atol=1e-6)
    # every frame's step CoT is the expert's label and states the true goal geometry (the expert.goal column)
    for item in first:
        (row,) = [r for r in item["language_events"] if r["style"] == "cot_step"]
        ok, reason = verify_completion(row["content"], gt_velocity=item["action"][:3].numpy(), gt_action=int(item["action"][3]))
        assert ok, reason
        distance, _ = stated_goal(row["content"])
        assert distance == pytest.approx(float(item["expert.goal"][0]), abs=0.05 + 1e-6)
    # the policy drove, 8 decisions of 3 steps at most (the expert's own episode of this seed is far longer)
    assert 8 < len(first) <= 24

    from lerobot_mobilevla.rl.visited_dataset import main as generator_main  # the rerun and refusals in this process

    capsys.readouterr()
    generator_main(args)
    assert "this run ran 0 policy episodes" in capsys.readouterr().out
    assert "use another --root" in refusal(generator_main, [*args, "--temperature=0.5"], capsys)
    bad = [f"--policy-path={tmp_path}", f"--root={tmp_path / 'x'}", f"--repo-id={REPO}"]
    assert "not a pretrained_model directory" in refusal(generator_main, bad, capsys)

    # lerobot-train continues the checkpoint on it (DAgger's supervised step)
    out = tmp_path / "train"
    train = subprocess.run([str(Path(sys.executable).parent / "lerobot-train"), f"--policy.path={sft_checkpoint}",
                            "--policy.device=cpu", "--policy.push_to_hub=false", f"--dataset.repo_id={REPO}",
                            f"--dataset.root={root}", f"--output_dir={out}", "--steps=2", "--batch_size=2", "--save_freq=2",
                            "--num_workers=0", "--wandb.enable=false", "--log_freq=1"],
                           capture_output=True, text=True, env=cli_env(tmp_path), timeout=400)
    assert train.returncode == 0, train.stderr[-3000:]
    assert (out / "checkpoints" / "last" / "pretrained_model" / "model.safetensors").is_file()


def test_one_frame_episodes_are_counted_not_written_and_a_rerun_skips_every_job_run(sft_checkpoint, tmp_path):
    import json

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = tmp_path / "sampled"
    # sampled hot, this checkpoint often stops (or writes no answer: the safe stop) at its first decision
    args = [f"--policy-path={sft_checkpoint}", f"--root={root}", f"--repo-id={REPO}", "--task=go_to,crawl",
            "--episodes=2", "--slots=4", "--seed=7", "--temperature=1.0", "--hold-steps=3"]
    done = run_generator(args, tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    written = LeRobotDataset(REPO, root=root).num_episodes
    skipped = int(done.stdout.split("(")[-1].split(" ended")[0])
    assert "this run ran 4 policy episodes" in done.stdout and written + skipped == 4 and f"wrote {written} of them" in done.stdout
    assert json.loads((root / "meta" / "mobilevla_visited_jobs.json").read_text()) == {"jobs_done": 4}
    again = run_generator(args, tmp_path)
    assert again.returncode == 0 and "this run ran 0 policy episodes" in again.stdout


def test_end_at_expert_stop_ends_the_episode_at_its_first_stop_label(sft_checkpoint):
    """Driven by a scripted expert that hovers where it would stop, the expert's label is `stop` step after
    step; `end_at_expert_stop` keeps the same frames up to the first of them and ends the episode there."""
    from lerobot_mobilevla.envs.expert import ScriptedExpert
    from lerobot_mobilevla.rl.policy_bridge import load_checkpoint
    from lerobot_mobilevla.rl.rollouts import EnvPool
    from lerobot_mobilevla.rl.visited_dataset import policy_episodes

    policy, preprocessor, _ = load_checkpoint(sft_checkpoint)
    actions = policy.config.actions
    stop_id, move_id = actions.index("stop"), actions.index("move")
    pool = EnvPool(policy.config, "quard")

    def run(end_at_expert_stop: bool) -> list:
        (env,) = pool.take(["go_to"])
        drivers: dict[int, ScriptedExpert] = {}

        def hover_where_the_expert_stops(running: list[int], seen: list[dict]) -> np.ndarray:
            out = []
            for j in running:
                driver = drivers.setdefault(j, ScriptedExpert(env.episode, env.world))
                command = driver.act()
                out.append(np.array([0, 0, 0, move_id], dtype=np.float32) if int(command[3]) == stop_id else command)
            return np.stack(out)

        (records,) = policy_episodes(policy, preprocessor, [env], [7], hold_steps=1, max_decisions=400,
                                     end_at_expert_stop=end_at_expert_stop, decide=hover_where_the_expert_stops)
        return records

    try:
        full, ended = run(False), run(True)
    finally:
        pool.close()
    full_stops = [n for n, rec in enumerate(full) if int(rec.action[3]) == stop_id]
    assert len(full_stops) > 5, f"the hovering body should be labelled stop again and again, got {full_stops}"
    assert len(ended) == full_stops[0] + 1 and int(ended[-1].action[3]) == stop_id
    assert [int(rec.action[3]) for rec in ended[:-1]].count(stop_id) == 0
    for a, b in zip(ended, full):
        np.testing.assert_array_equal(a.action, b.action)
