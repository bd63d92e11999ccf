"""The environment every test gives the real CLIs it runs in a subprocess: offline Hub, a private LeRobot
home under the test's tmp dir, EGL rendering, no W&B, and a thread count (2 cores are shared)."""

import os
from pathlib import Path


def cli_env(tmp_path: Path, threads: int = 1) -> dict[str, str]:
    return {**os.environ, "HF_HUB_OFFLINE": "1", "HF_LEROBOT_HOME": str(tmp_path / "hf_lerobot"),
            "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "OMP_NUM_THREADS": str(threads), "WANDB_MODE": "disabled"}
