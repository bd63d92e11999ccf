#!/usr/bin/env python
"""Train MobileVLA-R1 end to end from a preset: data, stage 1 (SFT through lerobot-train), stage 2 (GRPO).

    python train.py --config policy_configs/tiny.json                 # the embedded CPU default
    python train.py --config policy_configs/tiny.json --output-dir outputs/run2 --push-to-hub user/mobilevla-r1-tiny

Stages, each resumable (a finished stage is skipped; an interrupted lerobot-train run resumes from its
last checkpoint, saved every `sft.save_freq` steps, 1000 unless the preset says) and each checkpoint kept
under `<output-dir>/`:

1. `data/`: our MuJoCo expert's LeRobotDataset with step / episode / navigation CoT
   (`lerobot_mobilevla.envs.generate_dataset`), unless the preset names an existing dataset.
2. `sft/<phase>/`: the paper's cold start through the real `lerobot-train` CLI: first episode- and
   navigation-level CoT (`mobilevla_cot_reasoning` recipe), then the step-level subset
   (`mobilevla_cot_step`), the second phase starting from the first one's checkpoint.
3. `grpo/`: the GRPO stage (`lerobot_mobilevla.rl.stage`, the preset's "grpo" section: its typed config as JSON,
   `python -m lerobot_mobilevla.rl.stage --help`) from the SFT checkpoint: the paper's offline GRPO on
   step-level frames, or episodes GRPO; one run, or rounds of same-init runs and their weight averages.
4. `baselines/<name>/`: LeRobot policies (ACT) trained on the RGB-only copy of the same data (`data_rgb/`,
   made by `lerobot-edit-dataset`'s remove_feature: seconds, not a second render) with the same number of steps and batch size (or the steps a preset gives the baseline, to match CPU time).
5. `eval/`: `eval.py` over the task suite on held-out seeds: the paper's tables for our world
   (Markdown, CSV, PNG) and a few videos; printed at the end.

The final checkpoint is printed, a few of its decisions (reasoning text and command) are shown, and with
`--push-to-hub` it is uploaded with a model card stating data, stages and measured results.

Scaling out: `--num-processes N` runs both training stages under `accelerate launch` (N processes, DDP;
`--accelerate-config FILE` for a DeepSpeed / FSDP config such as `policy_configs/accelerate/`);
`--wandb` logs both stages to Weights & Biases (project `--wandb-project`, mode from `WANDB_MODE`).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

from lerobot_mobilevla.cli import docstring_parser

BIN = Path(sys.executable).parent
WANDB_PROJECT = "mobilevla-r1"
DONE = "stage_done.json"
SFT_SEED = 1000  # an SFT phase's lerobot-train --seed when neither the phase nor the preset's "sft" names one
SAVE_FREQ = 1000  # lerobot-train --save_freq (steps) when the preset's "sft" names none: what a killed run loses at most
PEAK_RSS = Path(__file__).resolve().parent / "scripts" / "peak_rss.py"  # the stages' launcher (peak memory)


def offset_seeds(preset: dict, offset: int) -> dict:
    """A copy of `preset` with every training seed + `offset` (each SFT phase's and the GRPO stage's, whose runs and
    rounds follow it), the data's unchanged: a second seed of a recipe on the same data."""
    preset = json.loads(json.dumps(preset))
    sft = preset["sft"]
    for phase in sft["phases"]:
        phase["seed"] = phase.get("seed", sft.get("seed", SFT_SEED)) + offset
    if preset.get("grpo"):
        from lerobot_mobilevla.rl.grpo import GRPOConfig

        loop = preset["grpo"].setdefault("grpo", {})
        loop["seed"] = loop.get("seed", GRPOConfig.seed) + offset
    return preset


def load_preset(path: Path) -> dict:
    if not path.is_file():
        raise SystemExit(f"--config {path}: no such file (presets: {sorted(p.name for p in Path('policy_configs').glob('*.json'))})")
    try:
        preset = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise SystemExit(f"--config {path}: not valid JSON ({exc})") from exc
    for key in ("data", "policy", "sft"):
        if key not in preset:
            raise SystemExit(f"--config {path}: missing the '{key}' section")
    if preset.get("grpo"):  # checked now, not after hours of SFT
        from lerobot_mobilevla.rl.stage_config import load_stage_config

        try:
            load_stage_config(preset["grpo"])
        except ValueError as exc:
            raise SystemExit(f"--config {path}: grpo section: {exc}") from exc
    return preset


def finished(stage_dir: Path) -> dict | None:
    marker = stage_dir / DONE
    return json.loads(marker.read_text()) if marker.is_file() else None


def mark_finished(stage_dir: Path, record: dict) -> dict:
    stage_dir.mkdir(parents=True, exist_ok=True)
    (stage_dir / DONE).write_text(json.dumps(record, indent=2))
    return record


def run(cmd: list[str], log: Path) -> dict:
    """Run a CLI with its output streamed to the terminal and to `log`; exits on failure.
    -> {"wall_s": wall seconds, "peak_rss_mb": the peak resident memory (MiB) of the CLI or of the largest
    process it waited for, measured by `scripts/peak_rss.py` (which keeps train.py's own memory out of it)}."""
    print("$", " ".join(cmd), flush=True)
    start = time.perf_counter()
    log.parent.mkdir(parents=True, exist_ok=True)
    usage_file = log.with_suffix(".peak_rss.json")
    with log.open("a") as out:
        proc = subprocess.Popen([sys.executable, str(PEAK_RSS), str(usage_file), *cmd], stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True, env={**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")})
        assert proc.stdout is not None
        for line in proc.stdout:
            out.write(line)
            if "torchcodec" not in line.lower() and "ffmpeg" not in line.lower():
                sys.stdout.write(line)
        code = proc.wait()
    if code != 0:
        raise SystemExit(f"{cmd[0]} failed with exit code {code}; full log: {log}")
    return {"wall_s": time.perf_counter() - start, "peak_rss_mb": json.loads(usage_file.read_text())["peak_rss_mb"]}


def stage_table(out: Path) -> str:
    """The finished stages under `out` in the order they finished, as Markdown: wall time and peak memory."""
    from lerobot_mobilevla.hub import stage_records

    rows = ["| stage | wall (s) | peak RSS (MiB) |", "|---|---|---|"]
    for name, record in stage_records(out):
        peak = record.get("peak_rss_mb")
        rows.append(f"| {name} | {record.get('wall_s', float('nan')):.0f} | {'-' if peak is None else f'{peak:.0f}'} |")
    return "\n".join(rows)


def data_location(preset: dict, out: Path) -> tuple[Path, str]:
    """The run's training dataset: (root, repo_id), the preset's own dataset or `<out>/data`."""
    data = preset["data"]
    if "root" in data:  # an existing LeRobotDataset (converted or recorded)
        return Path(data["root"]), data["repo_id"]
    return out / "data", data.get("repo_id", f"local/{preset.get('name', 'mobilevla')}_sim")


def sft_checkpoint_dir(preset: dict, out: Path) -> Path:
    """The last SFT phase's pretrained_model dir (what GRPO starts from)."""
    return out / "sft" / preset["sft"]["phases"][-1]["name"] / "checkpoints" / "last" / "pretrained_model"


#: the `data.generate` keys besides `episodes`, each passed as the generator's flag of the same name
GENERATE_KEYS = ("task", "seed", "image_size", "perturb_rate", "perturb_max_wz")


def stage_data(preset: dict, out: Path) -> tuple[Path, str]:
    root, repo_id = data_location(preset, out)
    if "root" in preset["data"] or finished(root.parent / "data_stage"):
        return root, repo_id
    gen = preset["data"]["generate"]
    cmd = [sys.executable, "-m", "lerobot_mobilevla.envs.generate_dataset", "--episodes", str(gen["episodes"]),
           "--root", str(root), "--repo-id", repo_id]
    # the keys a preset sets, each its generator flag; the generator's own defaults for the rest (one home)
    cmd += [arg for key in GENERATE_KEYS if key in gen for arg in (f"--{key.replace('_', '-')}", str(gen[key]))]
    usage = run(cmd, out / "logs" / "data.log")
    mark_finished(out / "data_stage", {"root": str(root), "repo_id": repo_id, **usage})
    return root, repo_id


def launcher(num_processes: int = 1, accelerate_config: Path | None = None) -> list[str]:
    """The prefix that starts a training stage's script: nothing for one process, else `accelerate launch`
    (`--multi_gpu`, i.e. DDP, also on CPU where it runs gloo, unless a config file says what to run)."""
    if num_processes <= 1 and accelerate_config is None:
        return []
    cmd = [str(BIN / "accelerate"), "launch", f"--num_processes={num_processes}", "--num_machines=1"]
    if accelerate_config is not None:
        return [*cmd, f"--config_file={accelerate_config}"]
    return [*cmd, "--multi_gpu", "--dynamo_backend=no"]


def wandb_sft_flags(project: str | None) -> list[str]:
    """lerobot-train's W&B flags: off, or on in `project` with the mode of `WANDB_MODE` (lerobot-train would
    otherwise force "online")."""
    if project is None:
        return ["--wandb.enable=false"]
    mode = os.environ.get("WANDB_MODE", "online")
    return ["--wandb.enable=true", f"--wandb.project={project}", f"--wandb.mode={mode if mode != 'dryrun' else 'offline'}"]


def _policy_flags(policy: dict) -> list[str]:
    return [f"--policy.{key}={value if isinstance(value, str) else json.dumps(value)}" for key, value in policy.items()]


def save_freq(sft: dict, steps: int) -> int:
    """A run's checkpoint interval in steps: the preset's `sft.save_freq` (else SAVE_FREQ), at most its `steps`."""
    return min(int(sft.get("save_freq", SAVE_FREQ)), steps)


def resumed_or_fresh(launch: list[str], checkpoint: Path, run_dir: Path, fresh: list[str]) -> list[str]:
    """The lerobot-train command of a run: its own `--resume` from `checkpoint` (the run's last one) when an
    interrupted run left one, else `fresh` (the run's flags) in a cleared `run_dir`."""
    if checkpoint.is_dir():
        return [*launch, str(BIN / "lerobot-train"), f"--config_path={checkpoint / 'train_config.json'}", "--resume=true"]
    shutil.rmtree(run_dir, ignore_errors=True)
    return [*launch, str(BIN / "lerobot-train"), *fresh]


def stage_sft(preset: dict, data_root: Path, repo_id: str, out: Path, launch: list[str] = (), wandb: str | None = None) -> Path:
    """The cold start, phase by phase through lerobot-train (`launch`: the `launcher` prefix, `wandb`: a W&B
    project). -> the last phase's pretrained_model dir."""
    sft = preset["sft"]
    previous: Path | None = None
    for phase in sft["phases"]:
        phase_dir = out / "sft" / phase["name"]
        checkpoint = phase_dir / "checkpoints" / "last" / "pretrained_model"
        if finished(phase_dir / "stage"):
            previous = checkpoint
            continue
        policy = {**preset["policy"], **phase.get("policy", {}), "recipe": phase["recipe"], "push_to_hub": "false"}
        if previous is None:
            source = [f"--policy.type={policy.pop('type', 'mobilevla_r1')}"]
        else:
            policy.pop("type", None)
            for key in ("preset", "model"):  # fixed by the checkpoint
                policy.pop(key, None)
            source = [f"--policy.path={previous}"]
        cmd = resumed_or_fresh(launch, checkpoint, phase_dir, [
            *source, *_policy_flags(policy), f"--output_dir={phase_dir}", f"--dataset.repo_id={repo_id}",
            f"--dataset.root={data_root}", f"--steps={phase['steps']}", f"--batch_size={sft.get('batch_size', 8)}",
            f"--log_freq={sft.get('log_freq', 25)}", f"--save_freq={save_freq(sft, phase['steps'])}",
            f"--num_workers={sft.get('num_workers', 0)}", *wandb_sft_flags(wandb),
            f"--seed={phase.get('seed', sft.get('seed', SFT_SEED))}"])
        usage = run(cmd, out / "logs" / f"sft_{phase['name']}.log")
        mark_finished(phase_dir / "stage", {"checkpoint": str(checkpoint), **usage, "recipe": phase["recipe"], "steps": phase["steps"]})
        previous = checkpoint
    assert previous is not None, "the preset's sft.phases is empty"
    return previous


def stage_grpo(preset: dict, sft_checkpoint: Path, data_root: Path, repo_id: str, out: Path, launch: list[str] = (),
               wandb: str | None = None) -> Path:
    """GRPO from the SFT checkpoint (lerobot_mobilevla.rl.stage). -> its pretrained_model dir."""
    grpo = preset.get("grpo")
    if not grpo:
        return sft_checkpoint
    return run_grpo(grpo, sft_checkpoint, data_root, repo_id, out / "grpo", out / "logs" / "grpo.log", launch, wandb)


def run_grpo(grpo: dict, sft_checkpoint: Path, data_root: Path, repo_id: str, grpo_dir: Path, log: Path,
             launch: list[str] = (), wandb: str | None = None) -> Path:
    """The GRPO stage (`grpo` = the preset's section, `stage_config.StageConfig` as JSON: one run, or rounds of runs
    and their weight averages) into `grpo_dir`, skipped when finished (`launch`: the `launcher` prefix; `wandb`: a
    W&B project). -> its pretrained_model."""
    checkpoint = grpo_dir / "pretrained_model"
    if finished(grpo_dir / "stage"):
        return checkpoint
    grpo_dir.mkdir(parents=True, exist_ok=True)
    config = grpo_dir / "stage_config.json"  # the section as the stage reads it (--config_path); the paths below
    config.write_text(json.dumps(grpo, indent=2))
    script = ["-m", "lerobot_mobilevla.rl.stage"]
    cmd = [*launch, *script] if launch else [sys.executable, *script]
    cmd += [f"--config_path={config}", f"--policy_path={sft_checkpoint}", f"--output_dir={grpo_dir}",
            f"--offline.dataset_root={data_root}", f"--offline.repo_id={repo_id}"]
    if wandb is not None:
        cmd += ["--wandb=true", f"--wandb_project={wandb}"]
    usage = run(cmd, log)
    mark_finished(grpo_dir / "stage", {"checkpoint": str(checkpoint), **usage})
    return checkpoint


def non_rgb_observations(data_root: Path) -> list[str]:
    """The dataset's observation features other than 3-channel cameras and `observation.state` (depth video,
    point cloud), from its `meta/info.json`."""
    features = json.loads((data_root / "meta" / "info.json").read_text())["features"]
    return [key for key, f in features.items() if key.startswith("observation.") and key != "observation.state"
            and not (f["dtype"] in ("video", "image") and f["shape"][-1] == 3)]


def stage_baselines(preset: dict, data_root: Path, repo_id: str, out: Path) -> dict[str, Path]:
    """LeRobot baselines (e.g. ACT) trained on the RGB-only copy of the same expert data (LeRobot's image policies
    take 3-channel cameras only; the copy is `lerobot-edit-dataset`'s remove_feature) with the same budget as SFT:
    SFT's steps and batch, or the baseline's own `"steps"` where the preset matches CPU time instead.
    -> name -> pretrained_model dir."""
    baselines = preset.get("baselines") or {}
    if not baselines:
        return {}
    rgb_root, rgb_repo = out / "data_rgb", f"{repo_id}_rgb"
    if not finished(out / "data_rgb_stage"):
        shutil.rmtree(rgb_root, ignore_errors=True)  # a copy interrupted while writing is made again
        cmd = [str(BIN / "lerobot-edit-dataset"), f"--repo_id={repo_id}", f"--root={data_root}", f"--new_repo_id={rgb_repo}",
               f"--new_root={rgb_root}", "--operation.type=remove_feature",
               f"--operation.feature_names={json.dumps(non_rgb_observations(data_root))}"]
        usage = run(cmd, out / "logs" / "data_rgb.log")
        mark_finished(out / "data_rgb_stage", {"root": str(rgb_root), **usage})
    sft = preset["sft"]
    sft_steps = sum(phase["steps"] for phase in sft["phases"])
    checkpoints = {}
    for name, baseline in baselines.items():
        policy = {key: value for key, value in baseline.items() if key != "steps"}
        steps = int(baseline.get("steps", sft_steps))  # a preset may match the CPU time instead of the steps
        run_dir = out / "baselines" / name
        checkpoint = run_dir / "checkpoints" / "last" / "pretrained_model"
        checkpoints[name] = checkpoint
        if finished(run_dir / "stage"):
            continue
        cmd = resumed_or_fresh([], checkpoint, run_dir, [
            *_policy_flags({**policy, "push_to_hub": "false"}), f"--dataset.repo_id={rgb_repo}", f"--dataset.root={rgb_root}",
            f"--output_dir={run_dir}", f"--steps={steps}", f"--batch_size={sft.get('batch_size', 8)}",
            f"--log_freq={sft.get('log_freq', 25)}", f"--save_freq={save_freq(sft, steps)}", "--num_workers=0",
            "--wandb.enable=false"])
        usage = run(cmd, out / "logs" / f"baseline_{name}.log")
        mark_finished(run_dir / "stage", {"checkpoint": str(checkpoint), **usage, "steps": steps})
    return checkpoints


def stage_eval(preset: dict, checkpoints: dict[str, Path], data_root: Path, out: Path) -> Path | None:
    """eval.py over the task suite (held-out seeds) -> the results.md path."""
    settings = preset.get("eval")
    if not settings:
        return None
    cmd = [sys.executable, str(Path(__file__).with_name("eval.py")), f"--out={out / 'eval'}", f"--train-dataset={data_root}"]
    for name, checkpoint in checkpoints.items():
        cmd.append(f"--policy={name}={checkpoint}")
    for key in ("episodes", "vln_episodes", "episode_length", "batch_size", "videos", "tasks"):
        if key in settings:
            cmd.append(f"--{key.replace('_', '-')}={settings[key]}")
    cmd += [f"--policy-override={key}={value}" for key, value in settings.get("policy_override", {}).items()]
    usage = run(cmd, out / "logs" / "eval.log")
    mark_finished(out / "eval_stage", {**usage, **settings})
    results = out / "eval" / "results.md"
    print("\n" + results.read_text())
    return results


def show_decisions(checkpoint: Path, data_root: Path, repo_id: str, count: int = 3) -> None:
    """Reload the checkpoint offline and print a few decisions on dataset frames."""
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_mobilevla.rl.policy_bridge import load_checkpoint

    policy, pre, post = load_checkpoint(checkpoint)
    dataset = LeRobotDataset(repo_id, root=data_root)
    starts = dataset.meta.episodes["dataset_from_index"]
    for i in range(min(count, len(starts))):
        sample = dataset[int(starts[i]) + 2]  # episodes 0, 1, 2: different tasks (the generator interleaves them)
        obs = {k: v for k, v in sample.items() if k.startswith("observation.")}
        obs["task"] = sample["task"]
        policy.reset()
        command = post(policy.select_action(pre(obs)))[0].tolist()
        label = policy.config.actions[int(command[3])]
        print(f"\ninstruction: {sample['task']}\nmodel output: {policy.last_reasoning[0]}\n"
              f"command: vx={command[0]:.2f} m/s vy={command[1]:.2f} m/s wz={command[2]:.2f} rad/s action={label}"
              f"   (dataset: {[round(x, 2) for x in sample['action'].tolist()]})")


def main(argv: list[str] | None = None) -> None:
    parser = docstring_parser(__doc__)
    parser.add_argument("--config", type=Path, required=True, help="a preset JSON in policy_configs/ (tiny.json, paper.json)")
    parser.add_argument("--output-dir", type=Path, default=None, help="default: outputs/<preset name>")
    parser.add_argument("--push-to-hub", metavar="REPO_ID", default=None, help="upload the final checkpoint with a model card")
    parser.add_argument("--skip-grpo", action="store_true", help="stop after stage 1 (SFT)")
    parser.add_argument("--skip-eval", action="store_true", help="do not train baselines nor run eval.py")
    parser.add_argument("--num-processes", type=int, default=1, help="run SFT and GRPO under `accelerate launch` on N processes")
    parser.add_argument("--accelerate-config", type=Path, default=None,
                        help="an `accelerate launch` config file (DeepSpeed / FSDP, e.g. policy_configs/accelerate/*.yaml)")
    parser.add_argument("--wandb", action="store_true", help="log SFT and GRPO to Weights & Biases (WANDB_MODE: online, offline)")
    parser.add_argument("--seed-offset", type=int, default=0,
                        help="add this to every training seed (SFT phases, GRPO) for another seed of the recipe; the data stays the preset's")
    parser.add_argument("--wandb-project", default=WANDB_PROJECT, help="the W&B project (with --wandb)")
    args = parser.parse_args(argv)
    if args.accelerate_config is not None and not args.accelerate_config.is_file():
        raise SystemExit(f"--accelerate-config {args.accelerate_config}: no such file")
    launch = launcher(args.num_processes, args.accelerate_config)
    wandb = args.wandb_project if args.wandb else None
    preset = load_preset(args.config)
    if args.seed_offset:
        preset = offset_seeds(preset, args.seed_offset)
    out = args.output_dir or Path("outputs") / preset.get("name", args.config.stem)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    data_root, repo_id = stage_data(preset, out)
    sft_checkpoint = checkpoint = stage_sft(preset, data_root, repo_id, out, launch, wandb)
    checkpoints = {"sft": sft_checkpoint}
    if not args.skip_grpo and preset.get("grpo"):
        checkpoint = checkpoints["grpo"] = stage_grpo(preset, sft_checkpoint, data_root, repo_id, out, launch, wandb)
    print(f"\nfinal checkpoint: {checkpoint}  ({time.perf_counter() - start:.0f} s this run so far)")
    show_decisions(checkpoint, data_root, repo_id)
    if not args.skip_eval:
        checkpoints.update(stage_baselines(preset, data_root, repo_id, out))
        stage_eval(preset, checkpoints, data_root, out)
    print(f"\nstages (as measured when each finished; stage_done.json):\n{stage_table(out)}")
    print(f"\ndone in {time.perf_counter() - start:.0f} s this run; outputs in {out}")
    if args.push_to_hub:
        from lerobot_mobilevla.hub import push_checkpoint

        push_checkpoint(checkpoint, args.push_to_hub, out)


if __name__ == "__main__":
    main()
