"""Test-wide settings: offscreen MuJoCo rendering with EGL, no Hub access, and one share of the cores per
pytest-xdist worker for the in-process torch work."""

import os

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")


def worker_threads() -> int:
    """Torch threads for this process: the cores divided among the xdist workers (`make test` runs 2 on 2 cores).
    torch takes every core by default, and 2 workers x 2 threads on 2 cores made in-process training 3-5x slower."""
    workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
    return max(1, (os.cpu_count() or 1) // workers)


def pytest_configure(config):
    import torch

    torch.set_num_threads(worker_threads())


@pytest.fixture
def local_hub():
    """A minimal Hugging Face Hub on 127.0.0.1 (`hub_server.LocalHub`) for the push and pull tests."""
    from hub_server import LocalHub

    with LocalHub() as hub:
        yield hub
