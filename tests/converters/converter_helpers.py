"""Helpers for the converter tests: fixture paths, and the real CLI run in this process or in a subprocess."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures" / "converters"
R2R_FIXTURE = FIXTURES / "r2r_vlnce_v1-3_preprocessed"
QUARD_REAL_FRAME = FIXTURES / "quard" / "go_avoid_green_cube_000000_image_000.png"


def convert(*args: str) -> subprocess.CompletedProcess:
    """``python -m dataset_converters ... --no-progress``'s own `main`, run in this process (`cli_env.run_main`). The
    Hub push and the teacher tests, which set the environment, and the kill test run the real subprocess (`run_cli`)."""
    from cli_env import run_main

    from dataset_converters.__main__ import main

    return run_main(main, [*args, "--no-progress"], "dataset_converters")


def run_cli(*args: str, timeout: float = 240, env: dict | None = None) -> subprocess.CompletedProcess:
    """Run ``python -m dataset_converters ...`` in a subprocess; returns the completed process."""
    full_env = {**os.environ, "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1", **(env or {})}
    return subprocess.run(
        [sys.executable, "-m", "dataset_converters", *args, "--no-progress"] if args and args[0] != "--help"
        else [sys.executable, "-m", "dataset_converters", *args],
        capture_output=True, text=True, timeout=timeout, env=full_env,
    )




QUARD_INFO_HEADER = ("urdf,instruction,traj_len,body_height_cmd,gait,step freq,footswing_height_cmd,"
                     "pitch_cmd,roll_cmd,stance_width_cmd,speed,obj_num,tar_obj,other_obj,is_success")


def make_quard_episode(episode_dir: Path, instruction: str, n_steps: int, size: tuple[int, int] = (64, 48),
                       vx: float = 0.4, rgb_frame: Path | None = None) -> None:
    """Write one QUARD episode in the QUART-Online raw layout (image/depth PNGs, pickled npy dicts, info.csv).

    Step ``i`` commands ``x_vel_cmd = vx``, ``yaw_vel_cmd = 0.01 * i``; its depth is ``1 + 0.1 * i`` m (uint16 mm).
    """
    import numpy as np
    import PIL.Image

    w, h = size
    for sub in ("image", "depth", "command", "action"):
        (episode_dir / sub).mkdir(parents=True, exist_ok=True)
    for i in range(n_steps):
        if rgb_frame is not None:
            PIL.Image.open(rgb_frame).convert("RGB").resize((w, h)).save(episode_dir / "image" / f"{i:03d}.png")
        else:
            rgb = np.zeros((h, w, 3), np.uint8)
            rgb[..., 0], rgb[..., 1] = (i * 11) % 256, np.arange(w, dtype=np.uint8)[None, :]
            PIL.Image.fromarray(rgb).save(episode_dir / "image" / f"{i:03d}.png")
        depth_mm = np.full((h, w), 1000 + 100 * i, np.uint16)
        PIL.Image.fromarray(depth_mm).save(episode_dir / "depth" / f"{i:03d}.png")
        command = {"x_vel_cmd": np.float64(vx), "y_vel_cmd": 0.0, "yaw_vel_cmd": 0.01 * i, "body_height_cmd": 0.0,
                   "step_frequency_cmd": 3.0, "gait ": np.array([0.5, 0.0, 0.0]), "footswing_height_cmd": 0.08,
                   "pitch_cmd": 0.0, "roll_cmd": 0.0, "stance_width_cmd": 0.25}
        np.save(episode_dir / "command" / f"{i:03d}.npy", command, allow_pickle=True)
        proprio = {"joint_pos": np.zeros(12, np.float32), "joint_vel": np.zeros(12, np.float32),
                   "body_linear_vel": np.array([vx * 0.9, 0.01, 0.0], np.float32),
                   "body_angular_vel": np.array([0.0, 0.0, 0.02], np.float32),
                   "contact_states": np.ones(4, np.float32), "body_pos": np.array([0.1 * i, 0.0, 0.3], np.float32),
                   "body_quat": np.array([0, 0, 0, 1], np.float32)}
        np.save(episode_dir / "action" / f"{i:03d}.npy", proprio, allow_pickle=True)
    (episode_dir / "info.csv").write_text(
        QUARD_INFO_HEADER + f"\ngo1.urdf,{instruction},{n_steps},0.0,trotting,3.0,0.08,0.0,0.0,0.25,normal,1,"
        "green cube,,True\n")


def make_quard_tree(root: Path, episodes: list[tuple[str, str, int]], size: tuple[int, int] = (64, 48)) -> Path:
    """``root/sim_quadruped_data_v1/<task_folder>/<NNNNNN>/`` for each ``(task_folder, instruction, n_steps)``."""
    base = root / "sim_quadruped_data_v1"
    for k, (folder, instruction, n) in enumerate(episodes):
        make_quard_episode(base / folder / f"{k:06d}", instruction, n, size)
    return root
