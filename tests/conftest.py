"""Test-wide settings: offscreen MuJoCo rendering with EGL and no Hub access."""

import os

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")


@pytest.fixture
def local_hub():
    """A minimal Hugging Face Hub on 127.0.0.1 (`hub_server.LocalHub`) for the push and pull tests."""
    from hub_server import LocalHub

    with LocalHub() as hub:
        yield hub
