"""eval.py and lerobot_mobilevla.evaluation: aggregation of LeRobot's eval_info.json (0.6.1 format, written
by hand here) and the env's episode log, the Markdown / CSV / PNG outputs, the reward-ablation layout, the
checkpoint -> env flags rule, and one real end-to-end run (generate data, lerobot-train, eval.py twice)."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from cli_env import cli_env, load_script, refusal

from lerobot_mobilevla import evaluation, metrics
from lerobot_mobilevla.envs import MobileVLAEnv

ROOT = Path(__file__).resolve().parents[1]
POOL_EVAL = ROOT / "scripts" / "pool_eval.py"


def load_eval_script():
    return load_script(ROOT / "eval.py", "eval_script")


def write_eval_info(run: Path, successes: list[bool], group: str = "mobilevla_quard") -> None:
    """eval_info.json exactly as lerobot-eval 0.6.1 writes it (eval_policy_all's return value)."""
    n = len(successes)
    rewards = [1.0 if s else 0.0 for s in successes]
    videos = [str(run / "videos" / f"{group}_0" / "eval_episode_0.mp4")]
    agg = {"avg_sum_reward": float(np.mean(rewards)), "avg_max_reward": float(np.mean(rewards)),
           "pc_success": 100.0 * sum(successes) / n, "n_episodes": n, "video_paths": videos, "predicted_video_paths": []}
    info = {
        "per_task": [{"task_group": group, "task_id": 0, "metrics": {
            "sum_rewards": rewards, "max_rewards": rewards, "successes": successes,
            "video_paths": videos, "predicted_video_paths": []}}],
        "per_group": {group: agg},
        "overall": {**agg, "eval_s": 1.5, "eval_ep_s": 1.5 / n},
    }
    run.mkdir(parents=True, exist_ok=True)
    (run / evaluation.EVAL_INFO).write_text(json.dumps(info, indent=2))


def write_log(run: Path, task: str, seeds, successes, vln=None) -> None:
    run.mkdir(parents=True, exist_ok=True)
    with (run / evaluation.EPISODE_LOG).open("a") as f:
        for k, (seed, ok) in enumerate(zip(seeds, successes, strict=True)):
            rec = {"suite": "vln" if task == "vln" else "quard", "task": task, "seed": seed, "steps": 10,
                   "called_stop": ok, "is_success": ok}
            if vln is not None:
                rec["vln_metrics"] = vln[k]
            f.write(json.dumps(rec) + "\n")


SEEDS = [10000, 10001, 10002, 10003]
VLN_EPISODES = [
    {"NE": 1.0, "OS": 1.0, "SR": 1.0, "SPL": 0.8, "nDTW": 0.9, "SDTW": 0.9},
    {"NE": 5.0, "OS": 1.0, "SR": 0.0, "SPL": 0.0, "nDTW": 0.5, "SDTW": 0.0},
    {"NE": 9.0, "OS": 0.0, "SR": 0.0, "SPL": 0.0, "nDTW": 0.1, "SDTW": 0.0},
    {"NE": 2.0, "OS": 1.0, "SR": 1.0, "SPL": 0.6, "nDTW": 0.7, "SDTW": 0.7},
]


@pytest.fixture
def two_policies(tmp_path) -> list[evaluation.RunResult]:
    """sft and grpo on go_to, crawl and vln; the expert from its episode log only."""
    plan = {
        ("sft", "go_to"): [True, False, False, True], ("sft", "crawl"): [False] * 4,
        ("grpo", "go_to"): [True, True, True, False], ("grpo", "crawl"): [True, False, False, False],
        ("expert", "go_to"): [True] * 4, ("expert", "crawl"): [True, True, True, False],
    }
    runs = []
    for (policy, task), oks in plan.items():
        run = tmp_path / policy / task
        if policy != "expert":
            write_eval_info(run, oks)
        write_log(run, task, SEEDS, oks)
        runs.append(evaluation.load_run(run, policy, task, SEEDS))
    for policy, vln in (("sft", VLN_EPISODES[1:3] * 2), ("grpo", VLN_EPISODES), ("expert", [VLN_EPISODES[0]] * 4)):
        run = tmp_path / policy / "vln"
        oks = [v["SR"] > 0.5 for v in vln]
        if policy != "expert":
            write_eval_info(run, oks, "mobilevla_vln")
        write_log(run, "vln", SEEDS, oks, vln)
        runs.append(evaluation.load_run(run, policy, "vln", SEEDS))
    return runs


def test_aggregation_of_lerobot_eval_info_and_episode_logs(two_policies):
    res = evaluation.aggregate(two_policies, ["sft", "grpo", "expert"])
    assert res.quard["sft"] == {"Go to": 0.5, "Crawl": 0.0, "Average": 0.25}
    assert res.quard["grpo"] == {"Go to": 0.75, "Crawl": 0.25, "Average": 0.5}
    assert res.quard["expert"]["Average"] == pytest.approx((1.0 + 0.75) / 2)
    assert list(res.quard["grpo"]) == ["Go to", "Crawl", "Average"]  # the paper's column order
    paper_columns = [{k: ep[k] for k in evaluation.VLN_COLUMNS} for ep in VLN_EPISODES]
    assert res.vln["grpo"] == pytest.approx(metrics.aggregate_vln(paper_columns))
    assert res.vln["grpo"]["NE"] == pytest.approx(4.25) and res.vln["grpo"]["SPL"] == pytest.approx(0.35)
    assert res.vln["sft"]["SR"] == 0.0 and res.vln["expert"]["SR"] == 1.0
    assert res.episodes["sft"] == {"go_to": 4, "crawl": 4, "vln": 4}


def test_markdown_csv_and_charts(two_policies, tmp_path):
    res = evaluation.aggregate(two_policies, ["sft", "grpo", "expert"])
    header = "Our MuJoCo world, 4 episodes per task, seeds 10000..10003: not QUARD / R2R-CE numbers."
    paths = evaluation.write_report(res, tmp_path / "out", header, ["runs/sft/go_to/videos/x.mp4"])
    md = paths["markdown"].read_text()
    assert header in md and "runs/sft/go_to/videos/x.mp4" in md
    assert "| Method | Distinguish | Go to | Go avoid | Go through | Crawl | Unload | Average |" in md
    assert "| grpo | - | 0.75 | - | - | 0.25 | - | 0.50 |" in md
    assert "| grpo | 4.25 | 75.0 | 50.0 | 35.0 | 55.0 |" in md  # NE m, OS SR SPL nDTW in %
    # q = (successes + 1) / (n + 2): sft 3/6, 1/6 -> SE 0.1273; grpo 4/6, 2/6 -> 0.1361; 1.96 * hypot = 0.365
    assert "grpo: QUARD average +25.0 points against sft (95% interval -11.5 to +61.5, episodes taken as independent)" in md
    assert "sft: 62.5 points below the expert's QUARD average (0.88)" in md
    assert "Reward ablation" not in md  # no grpo[...] names
    rows = list(csv.DictReader(paths["csv"].open()))
    got = {(r["policy"], r["table"], r["metric"]): float(r["value"]) for r in rows}
    assert got[("grpo", "quard", "Average")] == pytest.approx(0.5)
    assert got[("sft", "vln", "NE")] == pytest.approx(7.0)
    assert {r["episodes"] for r in rows if r["table"] == "quard"} == {"8"}
    import matplotlib.image

    for key in ("quard_png", "vln_png"):
        img = matplotlib.image.imread(paths[key])
        assert img.ndim == 3 and img.shape[1] > img.shape[0] > 200
        first_series = np.all(np.abs(img[..., :3] - np.array([0x1F, 0x77, 0xB4]) / 255) < 0.02, axis=-1)
        assert first_series.sum() > 100, f"{key}: no bars of the first policy drawn"


def test_reward_ablation_table_in_the_papers_order(tmp_path):
    names = ["grpo[movement,action,format]", "grpo[format]", "sft", "grpo[action+format]", "grpo[movement]",
             "grpo[movement,action]", "act"]
    runs = []
    for k, name in enumerate(names):
        oks = [True] * k + [False] * (len(names) - k)
        runs.append(evaluation.RunResult(name, "go_to", list(range(len(oks))), oks))
        runs.append(evaluation.RunResult(name, "vln", [0], [k % 2 == 0], [{**VLN_EPISODES[k % 4]}]))
    res = evaluation.aggregate(runs, names)
    order = [p for p, _ in evaluation.ablation_rows(res)]
    assert order == ["sft", "grpo[movement]", "grpo[format]", "grpo[movement,action]", "grpo[action+format]",
                     "grpo[movement,action,format]"]  # act is not part of it
    md = evaluation.ablation_markdown(res)
    lines = md.splitlines()
    assert lines[0].startswith("| R_m | R_action | R_format | SR (%) ↑ | SPL (%) ↑ | QUARD Avg ↑")
    assert lines[2].startswith("| ✗ | ✗ | ✗ |") and lines[2].endswith("| sft |")
    assert lines[-1].startswith("| ✓ | ✓ | ✓ |")
    assert evaluation.reward_set("grpo") == frozenset(evaluation.REWARDS)
    assert evaluation.reward_set("act") is None
    with pytest.raises(ValueError, match="'grpo\\[speed\\]'.*movement, action, format"):
        evaluation.reward_set("grpo[speed]")


def test_bad_run_files_name_the_file_and_what_was_expected(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / evaluation.EVAL_INFO).write_text(json.dumps({"aggregated": {"pc_success": 10.0}}))
    with pytest.raises(ValueError, match=r"eval_info.json: expected lerobot-eval's eval_info.json with a non-empty 'per_task'"):
        evaluation.load_run(run, "sft", "go_to", SEEDS)
    write_eval_info(run, [True, False])
    with pytest.raises(ValueError, match="2 episodes, expected 4"):
        evaluation.load_run(run, "sft", "go_to", SEEDS)
    write_eval_info(run, [True, False, True, True])
    (run / evaluation.EPISODE_LOG).write_text('{"seed": 10000, "is_success": true}\nnot json\n')
    with pytest.raises(ValueError, match=r"episodes.jsonl:2: not a JSON line"):
        evaluation.load_run(run, "sft", "go_to", SEEDS)
    (run / evaluation.EPISODE_LOG).write_text('{"seed": 10001, "is_success": true}\n')
    with pytest.raises(ValueError, match="seed 10001 is a success in one of"):
        evaluation.load_run(run, "sft", "go_to", SEEDS)
    (run / evaluation.EPISODE_LOG).unlink()
    with pytest.raises(ValueError, match="no vln_metrics for seeds"):
        evaluation.load_run(run, "sft", "vln", SEEDS)


def test_env_logs_seeded_episodes_only(tmp_path):
    log = tmp_path / "episodes.jsonl"
    env = MobileVLAEnv(suite="quard", task="go_to", image_size=16, num_points=8, episode_steps=2, episode_log=str(log))
    try:
        for seed in (None, 10007):  # an unseeded reset is what gymnasium's autoreset does: not logged
            env.reset(seed=seed)
            start_distance = env.goal_distance()
            for _ in range(2):
                env.step(np.array([0.3, 0.0, 0.0, 0.0], np.float32))
        end_distance = env.goal_distance()  # where the logged episode ended (m)
    finally:
        env.close()
    records = [json.loads(line) for line in log.read_text().splitlines()]
    assert records == [{"suite": "quard", "task": "go_to", "seed": 10007, "steps": 2, "called_stop": False, "is_success": False,
                        "goal_distance_m": round(end_distance, 3)}]
    assert end_distance != start_distance  # the body moved: the distance is the end pose's, not the start's


def test_env_flags_from_checkpoint_configs(tmp_path):
    script = load_eval_script()
    act, vla = tmp_path / "act", tmp_path / "vla"
    act.mkdir()
    vla.mkdir()
    (act / "config.json").write_text(json.dumps({"type": "act", "input_features": {
        "observation.images.rgb": {"type": "VISUAL", "shape": [3, 32, 32]}, "observation.state": {"type": "STATE", "shape": [5]}}}))
    (vla / "config.json").write_text(json.dumps({"type": "mobilevla_r1", "input_features": {
        "observation.images.rgb": {"type": "VISUAL", "shape": [3, 64, 64]},
        "observation.images.depth": {"type": "VISUAL", "shape": [1, 64, 64]},
        "observation.points": {"type": "STATE", "shape": [128, 3]}}}))
    assert script.env_flags_from_checkpoint(act).cli() == [
        "--env.image_size=32", "--env.use_depth=false", "--env.use_points=false"]
    assert script.env_flags_from_checkpoint(vla).cli() == [
        "--env.image_size=64", "--env.use_depth=true", "--env.use_points=true", "--env.num_points=128"]
    with pytest.raises(SystemExit, match="expected NAME=CHECKPOINT_DIR"):
        script.parse_policies(["sft"])
    with pytest.raises(SystemExit, match="config.json not found"):
        script.parse_policies([f"sft={tmp_path / 'nothing'}"])
    (tmp_path / "data" / "meta").mkdir(parents=True)
    (tmp_path / "data" / "meta" / "mobilevla_generator.json").write_text(json.dumps({"tasks": ["go_to"], "seed": 0, "episodes": 20}))
    with pytest.raises(SystemExit, match="overlap the training seeds 0..19"):
        script.check_held_out(tmp_path / "data", range(10, 15), ["go_to"])
    script.check_held_out(tmp_path / "data", range(10000, 10025), ["go_to"])


def run(cmd: list[str], tmp_path: Path, timeout: int = 300) -> subprocess.CompletedProcess:
    env = cli_env(tmp_path)
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env, cwd=tmp_path)
    assert done.returncode == 0, f"{cmd[:3]} failed:\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}"
    return done


@pytest.mark.e2e
def test_eval_py_end_to_end_on_the_shipped_checkpoint(tmp_path, monkeypatch):
    """The shipped checkpoint (trained through lerobot-train; the train.py pipeline test trains its own) evaluated by
    eval.py in a subprocess, against the seeds of a training set made here by the generator's own function."""
    from lerobot_mobilevla.envs.generate_dataset import generate

    data = tmp_path / "data"
    generate(["go_to"], 1, data, "local/eval_tiny", seed=0, image_size=64, num_points=16, progress=False)
    ckpt = ROOT / "checkpoints" / "tiny_scenes_stop_sft"
    out = tmp_path / "eval"
    args = [f"--policy=sft={ckpt}", "--out", str(out), "--episodes", "1", "--tasks", "go_to,vln", "--vln-episodes", "2",
            "--batch-size", "2", "--episode-length", "5", "--videos", "1", "--train-dataset", str(data)]
    first = run([sys.executable, str(ROOT / "eval.py"), *args], tmp_path)
    assert "eval runs" in first.stderr  # the progress bar over runs
    runs = out / "runs"
    info = json.loads((runs / "sft" / "go_to" / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 1  # lerobot-eval's own file
    log = [json.loads(x) for x in (runs / "sft" / "go_to" / "episodes.jsonl").read_text().splitlines()]
    assert [r["seed"] for r in log] == [10000] and 1 <= log[0]["steps"] <= 5  # held-out seed, episode cut at 5 steps
    command = (runs / "sft" / "go_to" / "eval.log").read_text().splitlines()[0]
    for flag in ("--env.task=go_to", "--env.image_size=64", "--env.use_depth=true", "--env.episode_length=5", "--seed=10000"):
        assert flag in command, flag
    assert len(list((runs / "sft" / "go_to" / "videos").rglob("*.mp4"))) == 1
    # VLN: two episodes in one batch of in-process envs, each writing its own metrics to the episode log
    vln_command = (runs / "sft" / "vln" / "eval.log").read_text().splitlines()[0]
    assert "--eval.batch_size=2" in vln_command and "--eval.use_async_envs=false" in vln_command
    vln_log = [json.loads(x) for x in (runs / "sft" / "vln" / "episodes.jsonl").read_text().splitlines()]
    assert sorted(r["seed"] for r in vln_log) == [10000, 10001]
    assert all(set(r["vln_metrics"]) >= {"NE", "OS", "SR", "SPL", "nDTW"} for r in vln_log)
    expert = [json.loads(x) for x in (runs / "expert" / "go_to" / "episodes.jsonl").read_text().splitlines()]
    assert [r["seed"] for r in expert] == [10000]
    md = (out / "results.md").read_text()
    assert "Our MuJoCo world, 1 episodes per QUARD task, 2 VLN episodes, seeds 10000..10001 (checked to be disjoint" in md
    assert "not QUARD / R2R-CE numbers" in md
    assert "| sft | - |" in md and "| expert | - |" in md
    assert (out / "results.csv").is_file() and (out / "quard_success.png").stat().st_size > 1000
    # resumable: a second call with the same settings (its main, in this process) runs nothing again
    stamp = (runs / "sft" / "go_to" / "eval_info.json").stat().st_mtime_ns
    time.sleep(0.01)
    monkeypatch.setenv("HF_LEROBOT_HOME", str(tmp_path / "hf_lerobot"))
    load_eval_script().main(args)
    assert (runs / "sft" / "go_to" / "eval_info.json").stat().st_mtime_ns == stamp


def test_pool_eval_pools_seed_sets_weighted_by_episodes(tmp_path, capsys):
    header = "policy,table,metric,value,episodes\n"
    first = tmp_path / "s10000.csv"
    first.write_text(header + "sft,quard,Go to,0.25,8\nsft,quard,Crawl,0.50,8\nsft,quard,Average,0.375,8\n"
                     "grpo,quard,Go to,1.0,8\ngrpo,quard,Crawl,0.0,8\nsft,vln,NE,7.0,4\n")
    second = tmp_path / "s20000.csv"
    second.write_text(header + "sft,quard,Go to,0.75,24\nsft,quard,Crawl,0.0,24\n")
    done = subprocess.run([sys.executable, str(POOL_EVAL), str(first), str(second)],  # the script as a user runs it
                          capture_output=True, text=True, env=cli_env(tmp_path), timeout=120)
    assert done.returncode == 0, done.stderr
    assert "| policy | Go to | Crawl | **Average** | ± 95% | episodes | seed sets |" in done.stdout
    # sft: Go to (0.25 * 8 + 0.75 * 24) / 32 = 0.625, Crawl 4 / 32 = 0.125, average 0.375, 16 episodes a task;
    # 95%: q = 11/18, 3/18 -> 1.96 * sqrt(sum q (1 - q) / 18) / 2 = 0.142; grpo found once, 4 a task: q = 5/6, 1/6
    assert "| sft | 0.625 | 0.125 | **0.375** | 0.142 | 32 | 2 |" in done.stdout
    assert "| grpo | 1.000 | 0.000 | **0.500** | 0.211 | 8 | 1 |" in done.stdout
    assert "- grpo - sft: +12.5 points (95% interval -12.9 to +37.9; episodes taken as independent)" in done.stdout
    bad = tmp_path / "bad.csv"
    bad.write_text("policy,table,metric\nsft,quard,Go to\n")
    assert f"{bad}: no 'value' column" in refusal(pool_eval_main(), [str(bad)], capsys)  # the rest in this process


def pool_eval_main():
    return load_script(POOL_EVAL, "pool_eval").main


def test_pool_eval_along_gives_each_change_its_cosine_and_projection_on_a_reference_change(tmp_path, capsys):
    header = "policy,table,metric,value,episodes\n"
    results = tmp_path / "results.csv"
    rows = {"sft": (0.5, 0.5), "greedy": (0.7, 0.3), "grpo": (0.6, 0.5), "flat": (0.5, 0.5)}
    results.write_text(header + "".join(f"{p},quard,Go to,{a},8\n{p},quard,Crawl,{c},8\n" for p, (a, c) in rows.items()))
    main, args = pool_eval_main(), [str(results), "--along"]
    capsys.readouterr()
    main([*args, "greedy"])
    out = capsys.readouterr().out
    assert "| policy (change from sft, points) | Go to | Crawl | cosine with greedy's | along greedy's |" in out
    assert "| greedy | +20.0 | -20.0 | +1.00 | +1.00 |" in out
    # grpo (+10, 0) against greedy (+20, -20): cosine 200 / (10 * 28.28) = 0.71, projection 200 / 800 = 0.25
    assert "| grpo | +10.0 | +0.0 | +0.71 | +0.25 |" in out
    assert "| flat | +0.0 | +0.0 | - | +0.00 |" in out
    for bad, message in (("nobody", "--along nobody: expected one of the pooled policies after the first"),
                         ("flat", "--along flat: its per-task successes equal sft's, so there is no direction")):
        assert message in refusal(main, [*args, bad], capsys)


def test_pool_eval_endings_count_successes_failed_stops_and_time_outs_from_the_run_folders(tmp_path, capsys):
    def run_folder(out, policy, task, seeds, records):
        run = out / "runs" / policy / task
        run.mkdir(parents=True)
        (run / "run.json").write_text(json.dumps({"policy": policy, "task": task, "seeds": list(seeds)}))
        # failed stops log where they ended: 0.5 m past the seed's last digit (seed 10001: 1.5 m; 20000: 0.5 m)
        (run / "episodes.jsonl").write_text("".join(json.dumps({"seed": seed, "called_stop": stop, "is_success": ok}
                                                               | ({"goal_distance_m": seed % 10 + 0.5} if stop and not ok else {})) + "\n"
                                                    for seed, stop, ok in records))

    header = "policy,table,metric,value,episodes\n"
    sets = []
    for offset, records in ((10000, [(True, True), (True, False), (False, False)]), (20000, [(True, False), (False, False), (True, True)])):
        out = tmp_path / f"s{offset}"
        out.mkdir()
        (out / "results.csv").write_text(header + "sft,quard,Go to,0.333,3\nsft,quard,Average,0.333,3\n")
        run_folder(out, "sft", "go_to", (offset, offset + 3), [(offset + k, stop, ok) for k, (stop, ok) in enumerate(records)])
        run_folder(out, "sft", "vln", (offset, offset + 1), [(offset, True, False)])  # VLN runs are not counted
        sets.append(out / "results.csv")
    # a rerun's appended record for seed 10000 does not replace the first
    with (tmp_path / "s10000" / "runs" / "sft" / "go_to" / "episodes.jsonl").open("a") as f:
        f.write(json.dumps({"seed": 10000, "called_stop": False, "is_success": False}) + "\n")
    main, args = pool_eval_main(), ["--endings", *map(str, sets)]
    capsys.readouterr()
    main(args)
    out = capsys.readouterr().out
    assert "| policy (success / failed stop / time-out) | go_to | all tasks |" in out
    assert "| sft | 2 / 2 / 2 | 2 / 2 / 2 |" in out
    assert "| policy (failed stops: median goal distance m (n)) | go_to | all tasks |" in out
    assert "| sft | 1.00 (2) | 1.00 (2) |" in out  # the median of 1.5 m and 0.5 m
    # a seed the log lacks is named with its file
    log = tmp_path / "s20000" / "runs" / "sft" / "go_to" / "episodes.jsonl"
    log.write_text(log.read_text().splitlines()[0] + "\n")
    assert f"{log}: no record with a boolean 'called_stop' for seeds [20001, 20002]" in refusal(main, args, capsys)
