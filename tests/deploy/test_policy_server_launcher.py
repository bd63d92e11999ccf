"""The launcher's own flag: `--obs_similarity_atol` leaves argv before LeRobot's parser sees it, and a bad value
is refused naming the flag (the served behaviour is tests/deploy/test_async_inference_e2e.py's)."""

from __future__ import annotations

import pytest

from lerobot_mobilevla.deploy.policy_server import DEFAULT_SIMILARITY_ATOL, pop_similarity_atol


@pytest.mark.parametrize("flag", [["--obs_similarity_atol=0.5"], ["--obs_similarity_atol", "0.5"]])
def test_the_flag_is_taken_off_argv(flag):
    argv = ["policy_server", "--host=127.0.0.1", *flag, "--port=8080"]
    assert pop_similarity_atol(argv) == 0.5
    assert argv == ["policy_server", "--host=127.0.0.1", "--port=8080"]


def test_default_and_bad_values():
    argv = ["policy_server", "--fps=10"]
    assert pop_similarity_atol(argv) == DEFAULT_SIMILARITY_ATOL == 0.0 and argv == ["policy_server", "--fps=10"]
    for bad in ("-1", "nan", "one"):
        with pytest.raises(SystemExit, match=f"--obs_similarity_atol: expected a norm >= 0.*'{bad}'"):
            pop_similarity_atol([f"--obs_similarity_atol={bad}"])
