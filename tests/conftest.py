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


def pytest_collection_modifyitems(config, items):
    """Files holding an `e2e` test (minutes of CLI runs) first, the rest after, each group in collection order.
    `make test` hands whole files to the two workers in this order (`--dist loadfile --no-loadscope-reorder`): with
    the longest files started first the short ones fill in at the end, where xdist's default order (files with
    the most tests first) left the one-test, three-minute `test_train_pipeline.py` for last, one worker idle."""
    slow_files = {item.path for item in items if item.get_closest_marker("e2e")}
    items.sort(key=lambda item: item.path not in slow_files)


@pytest.fixture
def local_hub():
    """A minimal Hugging Face Hub on 127.0.0.1 (`hub_server.LocalHub`) for the push and pull tests."""
    from hub_server import LocalHub

    with LocalHub() as hub:
        yield hub
