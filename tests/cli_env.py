"""The environment every test gives the real CLIs it runs in a subprocess: offline Hub, a private LeRobot
home under the test's tmp dir, EGL rendering, no W&B, and a thread count (2 cores are shared); and
`load_script`, which imports one of the repo's scripts (eval.py, train.py, scripts/*.py) as a module."""

import importlib.util
import os
import sys
from pathlib import Path
from types import ModuleType


def cli_env(tmp_path: Path, threads: int = 1) -> dict[str, str]:
    return {**os.environ, "HF_HUB_OFFLINE": "1", "HF_LEROBOT_HOME": str(tmp_path / "hf_lerobot"),
            "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "OMP_NUM_THREADS": str(threads), "WANDB_MODE": "disabled"}


def load_script(path: Path, name: str) -> ModuleType:
    """The script at `path` imported as module `name` (registered in sys.modules: its dataclasses look it up)."""
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module
