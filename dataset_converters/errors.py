"""The one error type converters raise for bad source data."""

from __future__ import annotations

from pathlib import Path


class SourceError(ValueError):
    """A source file is unreadable or not in the expected layout.

    The message always names the file (``path``) and says what was wrong and what was expected;
    with ``--skip-bad`` the item it belongs to is skipped and reported instead of stopping the run.
    """

    def __init__(self, path: str | Path, problem: str):
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")
