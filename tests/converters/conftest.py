"""Fixtures for the converter tests."""

from __future__ import annotations

from pathlib import Path

import pytest
from converter_helpers import R2R_FIXTURE


@pytest.fixture
def r2r_copy(tmp_path: Path) -> Path:
    """A writable copy of the real trimmed R2R-CE sample (20 episodes, split val_unseen)."""
    import shutil

    dst = tmp_path / "r2r_src"
    shutil.copytree(R2R_FIXTURE, dst)
    return dst
