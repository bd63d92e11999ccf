"""The miniature NaVILA + Depth Anything V2 checkpoints (`mini_navila`), written once per test session."""

from __future__ import annotations

from pathlib import Path

import pytest
from mini_navila import write_mini_depth_anything, write_mini_navila


@pytest.fixture(scope="session")
def mini_checkpoints(tmp_path_factory) -> tuple[Path, Path]:
    """(NaVILA root, Depth Anything root) in their exact on-disk layouts, random weights."""
    root = tmp_path_factory.mktemp("mini_checkpoints")
    return write_mini_navila(root / "navila"), write_mini_depth_anything(root / "depth_anything")
