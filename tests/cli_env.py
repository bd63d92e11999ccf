"""The environment every test gives the real CLIs it runs in a subprocess: offline Hub, a private LeRobot
home under the test's tmp dir, EGL rendering, no W&B, and a thread count (2 cores are shared);
`load_script`, which imports one of the repo's scripts (eval.py, train.py, scripts/*.py) as a module; and
`refusal`, a CLI's refusal checked in this process (a subprocess pays about 7 s of imports to print one line), and
`run_main`, a CLI's main run in this process as a completed process."""

import importlib.util
import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from types import ModuleType

import pytest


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


def refusal(main: Callable[[list[str]], object], args: list[str], capsys: pytest.CaptureFixture) -> str:
    """What the CLI entry point `main(argv)` refuses `args` with, run in this process: its SystemExit message
    (what `python -m ...` would print to stderr before exiting 1) plus anything it wrote to stderr (argparse's
    `error`, exit 2). Fails the test when `main` returns or exits 0."""
    capsys.readouterr()
    with pytest.raises(SystemExit) as stopped:
        main(args)
    code = stopped.value.code
    assert code not in (0, None), f"{args}: expected a refusal, got exit {code!r}"
    return (code if isinstance(code, str) else "") + capsys.readouterr().err


def run_main(main: Callable[[list[str]], object], args: list[str], name: str, threads: int = 1) -> subprocess.CompletedProcess:
    """A CLI's `main(args)` run in this process (a subprocess pays about 7 s of imports a call), as the completed
    process `python -m name ARGS` would give: the exit code (`main`'s int return or SystemExit's; 1 and the traceback
    on stderr for an exception) and what it printed; with `threads` torch threads, as `cli_env` gives a subprocess
    (a test run without xdist would otherwise train on every core, beside whatever else runs)."""
    import contextlib
    import io
    import traceback

    import torch

    out, err, before = io.StringIO(), io.StringIO(), torch.get_num_threads()
    torch.set_num_threads(threads)
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            returned = main(args)
            code = returned if isinstance(returned, int) else 0
        except SystemExit as stopped:
            code = stopped.code if isinstance(stopped.code, int) else (0 if stopped.code is None else 1)
            if isinstance(stopped.code, str):
                print(stopped.code, file=sys.stderr)
        except Exception:  # noqa: BLE001 - reported as the subprocess would: exit 1 and the traceback
            code = 1
            traceback.print_exc()
        finally:
            torch.set_num_threads(before)
    return subprocess.CompletedProcess([name, *args], code, out.getvalue(), err.getvalue())


def accelerate_launch(num_processes: int = 2) -> list[str]:
    """The command prefix `accelerate launch` of `num_processes` DDP processes on this machine (`--multi_gpu`:
    gloo on CPU; plain `--cpu` would run one process), on a free port of 127.0.0.1."""
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    return [sys.executable, "-m", "accelerate.commands.launch", "--multi_gpu", f"--num_processes={num_processes}",
            "--num_machines=1", "--mixed_precision=no", "--dynamo_backend=no", f"--main_process_port={port}"]
