"""Generate a LeRobotDataset of scripted-expert episodes with MobileVLA-CoT text.

    python -m lerobot_mobilevla.envs.generate_dataset --task all --episodes 2 \
        --root data/mobilevla_sim --repo-id local/mobilevla_sim --seed 0 [--push-to-hub]

`--task` is a QUARD task, `vln`, a comma list, or `all` (the six QUARD tasks and vln). Jobs are
(task, seed + k) for k < episodes, interleaved over tasks; episode i of the dataset is job i, so
re-running with the same arguments (or more episodes) skips what is saved and never duplicates. The
CoT rows (step / episode / nav) are kept per episode under `meta/mobilevla_cot/` and written into the
language columns with `write_cot_rows` at the end of every run.
Features: RGB video, depth video ((H, W, 1) float32 metres, `is_depth_map` and the intrinsics in its
info), points, state, action (CONTRACTS.md sections 2-3), task, and the expert's privileged goal geometry
`expert.goal` = [distance (m), bearing (rad, + = left)] (a training target only, never a policy input).
fps 10. `--perturb-rate` > 0 perturbs the turn rate the body executes now and then, the labels staying the
expert's (`rollout.TurnPerturbation`): the expert's recoveries from headings it would not take itself.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import asdict
from pathlib import Path

import numpy as np
from tqdm import tqdm

from lerobot_mobilevla.cli import docstring_parser
from lerobot_mobilevla.cot import verify_completion
from lerobot_mobilevla.data.video import ONE_FILE_PER_EPISODE_MB
from lerobot_mobilevla.keys import ACTION, EXPERT_GOAL, OBS_DEPTH, OBS_POINTS, OBS_RGB, OBS_STATE
from lerobot_mobilevla.robots.sim_robot import ACTION_NAMES

from .cot_text import CoTRecorder
from .gym_env import MobileVLAEnv
from .quard import QUARD_TASKS
from .rollout import StepRecord, TurnPerturbation, expert_rollout
from .world import STATE_NAMES

ALL_TASKS = (*QUARD_TASKS, "vln")
GOAL_KEY = EXPERT_GOAL
GOAL_NAMES = ["goal_distance_m", "goal_bearing_rad"]
GENERATOR_META = "meta/mobilevla_generator.json"
COT_DIR = "meta/mobilevla_cot"


def parse_tasks(text: str) -> list[str]:
    """`all`, one task or a comma list -> task names; unknown names list the valid ones."""
    tasks = list(ALL_TASKS) if text == "all" else [t.strip() for t in text.split(",") if t.strip()]
    bad = [t for t in tasks if t not in ALL_TASKS]
    if bad or not tasks:
        raise SystemExit(f"--task {text!r}: unknown {bad or 'empty'}; valid: all, {', '.join(ALL_TASKS)}")
    return tasks


def dataset_features(env: MobileVLAEnv, use_depth: bool = True, use_points: bool = True) -> dict:
    """LeRobot features of this world's frames (CONTRACTS.md section 3); depth and points optional
    (an RGB-only dataset is what LeRobot's 3-channel image policies such as ACT can train on)."""
    cam = env.config.camera
    intr = {f"camera.{k}": float(v) for k, v in env.intrinsics.items() if k in ("fx", "fy", "cx", "cy")}
    hw = [cam.height, cam.width]
    features = {
        OBS_RGB: {"dtype": "video", "shape": (*hw, 3), "names": ["height", "width", "channels"], "info": dict(intr)},
        OBS_DEPTH: {
            "dtype": "video", "shape": (*hw, 1), "names": ["height", "width", "channels"],
            "info": {"is_depth_map": True, **intr},
        },
        OBS_POINTS: {"dtype": "float32", "shape": (env.config.num_points, 3), "names": None},
        OBS_STATE: {"dtype": "float32", "shape": (len(STATE_NAMES),), "names": list(STATE_NAMES)},
        ACTION: {"dtype": "float32", "shape": (4,), "names": list(ACTION_NAMES)},
        GOAL_KEY: {"dtype": "float32", "shape": (len(GOAL_NAMES),), "names": GOAL_NAMES},
    }
    if not use_depth:
        del features[OBS_DEPTH]
    if not use_points:
        del features[OBS_POINTS]
    return features


def jobs(tasks: list[str], episodes: int, seed: int) -> list[tuple[str, int]]:
    """(task, episode seed) in dataset order: interleaved, so more episodes only appends."""
    return [(task, seed + k) for k in range(episodes) for task in tasks]


def expert_frame(rec: StepRecord, task: str) -> dict:
    """One dataset frame of an expert step (all of `dataset_features`' keys; drop the unused ones)."""
    obs = rec.observation
    return {
        OBS_RGB: obs["pixels"]["rgb"],
        OBS_DEPTH: obs["depth"],
        OBS_POINTS: obs["points"],
        OBS_STATE: obs["agent_pos"],
        ACTION: rec.action,
        GOAL_KEY: np.array([rec.facts["goal_distance"], math.radians(rec.facts["goal_bearing_deg"])], dtype=np.float32),
        "task": task,
    }


def _check_resume(root: Path, settings: dict) -> None:
    path = root / GENERATOR_META
    if path.exists():
        old = json.loads(path.read_text())
        same = {k: v for k, v in old.items() if k != "episodes"} == {k: v for k, v in settings.items() if k != "episodes"}
        if not same:
            raise SystemExit(f"{path}: dataset was generated with {old}, not {settings}; use another --root")


class EpisodeWriter:
    """A generator dataset opened for writing (created, or resumed when `root` has one made with the same
    `settings`): whole episodes in, each with its CoT rows; `close` finalizes it and writes the language
    columns."""

    def __init__(self, root: Path, repo_id: str, settings: dict, env: MobileVLAEnv, use_depth: bool = True,
                 use_points: bool = True) -> None:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        self.root, self.repo_id = Path(root), repo_id
        self.features = dataset_features(env, use_depth, use_points)
        self.fps = env.config.fps
        if (self.root / "meta" / "info.json").exists():
            _check_resume(self.root, settings)
            self.dataset = LeRobotDataset.resume(repo_id, root=self.root)
        else:
            self.dataset = LeRobotDataset.create(repo_id, fps=self.fps, features=self.features, root=self.root,
                                                 robot_type="mobilevla_sim_go2", use_videos=True,
                                                 video_files_size_in_mb=ONE_FILE_PER_EPISODE_MB)
        self.done = self.dataset.meta.total_episodes  # episodes already saved (a resumed run skips them)
        # a resumed dataset already has language columns (written at close); add_frame must be given them, and
        # LeRobot drops what it is given there: write_cot_rows fills them in for every episode at the end
        self._language_keys = [k for k in ("language_persistent", "language_events") if k in self.dataset.features]
        (self.root / COT_DIR).mkdir(parents=True, exist_ok=True)
        episodes = settings.get("episodes", 0)
        per_task = self.done // max(len(settings.get("tasks", [])), 1)
        (self.root / GENERATOR_META).write_text(json.dumps({**settings, "episodes": max(episodes, per_task)}, indent=1))

    def write(self, records: list[StepRecord], task_description: str, rows: list[dict], where: str) -> None:
        """One episode: a frame per record (`expert_frame`) and its CoT rows, each verified against the CoT
        contract first (`where` names the episode in the error)."""
        for row in rows:
            ok, reason = verify_completion(row["content"])
            if not ok:
                raise RuntimeError(f"{where}: generated CoT fails verification ({reason}): {row['content']}")
        for rec in records:
            frame = {**expert_frame(rec, task_description), **dict.fromkeys(self._language_keys)}
            self.dataset.add_frame({k: v for k, v in frame.items()
                                    if k in self.features or k == "task" or k in self._language_keys})
        self.dataset.save_episode()
        (self.root / COT_DIR / f"episode_{self.done:06d}.json").write_text(json.dumps(rows))
        self.done += 1

    def close(self, push_to_hub: bool = False) -> None:
        """Finalize the dataset, write every episode's CoT rows into the language columns, push if asked."""
        from lerobot_mobilevla.data.language import write_cot_rows

        self.dataset.finalize()
        rows_by_episode = {
            int(p.stem.split("_")[1]): json.loads(p.read_text()) for p in sorted((self.root / COT_DIR).glob("episode_*.json"))
        }
        write_cot_rows(self.root, rows_by_episode)
        if push_to_hub:
            from lerobot_mobilevla.hub import push_dataset

            push_dataset(self.root, self.repo_id)


def generate(
    tasks: list[str], episodes: int, root: Path, repo_id: str, seed: int, image_size: int = 128,
    num_points: int = 256, push_to_hub: bool = False, progress: bool = True, use_depth: bool = True,
    use_points: bool = True, perturb_rate: float = 0.0, perturb_max_wz: float = TurnPerturbation.max_wz,
) -> dict:
    """Generate (or resume) the dataset (`perturb_rate` > 0: the expert's executed turn rate perturbed, its labels
    kept: `rollout.TurnPerturbation`); returns {"episodes": total, "frames": added, "success": {...}}."""
    perturbation = TurnPerturbation(perturb_rate, perturb_max_wz) if perturb_rate > 0 else None
    settings = {"tasks": tasks, "seed": seed, "image_size": image_size, "num_points": num_points,
                "depth": use_depth, "points": use_points, "episodes": episodes}
    if perturbation is not None:  # only then: datasets made before the option resume as they were
        settings["perturbation"] = asdict(perturbation)
    envs = {t: MobileVLAEnv(suite="vln" if t == "vln" else "quard", task=t,
                            image_size=image_size, num_points=num_points) for t in tasks}
    writer = EpisodeWriter(root, repo_id, settings, next(iter(envs.values())), use_depth, use_points)
    done = writer.done
    todo = jobs(tasks, episodes, seed)[done:]
    frames, results = 0, []
    bar = tqdm(todo, desc="expert episodes", unit="ep", disable=not progress)
    for task, ep_seed in bar:
        env = envs[task]
        cot_rng = np.random.default_rng([ep_seed, ALL_TASKS.index(task), 7])
        records = list(expert_rollout(env, ep_seed, perturbation=perturbation))
        assert env.episode is not None
        recorder = CoTRecorder(env.episode, writer.fps, cot_rng)
        for n, rec in enumerate(records):
            recorder.add_step(n, rec.facts, rec.action)
        success = bool(records[-1].info["is_success"])
        writer.write(records, env.task_description, recorder.finish(success, len(records)), f"{task} seed {ep_seed}")
        frames += len(records)
        results.append((task, success))
        bar.set_postfix(task=task, ok=success)
    writer.close(push_to_hub)
    for env in envs.values():
        env.close()
    return {"episodes": done + len(todo), "frames": frames, "success": results}


def main(argv: list[str] | None = None) -> None:
    parser = docstring_parser(__doc__)
    parser.add_argument("--task", default="all", help=f"all, or a comma list of {', '.join(ALL_TASKS)}")
    parser.add_argument("--episodes", type=int, default=2, help="episodes per task")
    parser.add_argument("--root", type=Path, required=True)
    parser.add_argument("--repo-id", required=True)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--image-size", type=int, default=128)
    parser.add_argument("--num-points", type=int, default=256)
    parser.add_argument("--no-depth", action="store_true", help="leave the depth camera out (RGB-only policies)")
    parser.add_argument("--no-points", action="store_true", help="leave the point cloud out")
    parser.add_argument("--perturb-rate", type=float, default=0.0,
                        help="chance a control step starts a 0.5-1.5 s offset of up to 0.6 rad/s on the executed turn "
                             "rate, the labels staying the expert's (DART); 0: the plain expert")
    parser.add_argument("--perturb-max-wz", type=float, default=TurnPerturbation.max_wz,
                        help="the largest offset (rad/s) a perturbation segment puts on the executed turn rate; above "
                             "the expert's own 1 rad/s it overpowers the expert's correction and can turn the target out of view")
    parser.add_argument("--push-to-hub", action="store_true")
    args = parser.parse_args(argv)
    if args.episodes < 1:
        raise SystemExit(f"--episodes {args.episodes}: must be at least 1")
    if not 0.0 <= args.perturb_rate <= 1.0:
        raise SystemExit(f"--perturb-rate {args.perturb_rate}: expected a probability in [0, 1]")
    if not args.perturb_max_wz > 0:
        raise SystemExit(f"--perturb-max-wz {args.perturb_max_wz}: expected an offset > 0 rad/s")
    logging.basicConfig(level=logging.WARNING)
    out = generate(parse_tasks(args.task), args.episodes, args.root, args.repo_id, args.seed, args.image_size,
                   args.num_points, args.push_to_hub, use_depth=not args.no_depth, use_points=not args.no_points,
                   perturb_rate=args.perturb_rate, perturb_max_wz=args.perturb_max_wz)
    ok = sum(s for _, s in out["success"])
    print(f"dataset {args.root}: {out['episodes']} episodes; this run added {len(out['success'])} episodes, "
          f"{out['frames']} frames, expert success {ok}/{len(out['success'])}")


if __name__ == "__main__":
    main()
