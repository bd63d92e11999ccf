"""The research scripts' tests, outside `make test` (run: `python -m pytest -p no:cacheprovider -q research/tests`):
the suite's settings (`tests/conftest.py`) and its helpers (`tests/cli_env.py`, `tests/rl/grpo_stage_helpers.py`)."""

import importlib.util
import sys
from pathlib import Path

TESTS = Path(__file__).resolve().parents[2] / "tests"
sys.path[:0] = [str(TESTS), str(TESTS / "rl"), str(TESTS.parent / "research")]  # research/: the scripts import each other
_spec = importlib.util.spec_from_file_location("suite_conftest", TESTS / "conftest.py")
_suite = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_suite)  # its environment (offscreen EGL, no Hub access)
pytest_configure = _suite.pytest_configure

# The session fixtures this folder's tests share (imported here, not in each test module, where they would
# shadow the imported name: ruff's F811)
from grpo_stage_helpers import expert_dataset, sft_checkpoint  # noqa: E402, F401
