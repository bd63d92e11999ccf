"""`benchmarks/bench_gpu.py --tiny` on CPU: every section of the GPU benchmark (decision latency with the KV cache,
one SFT step and one GRPO step with LoRA and gradient checkpointing) runs and reports finite figures, so the
script is known to work before a GPU is lent. Its `--scaling` section (a 2-process SFT step) is left out here:
two-process lerobot-train runs in tests/policy/test_accelerate_sft.py."""

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
from cli_env import cli_env

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.e2e
def test_bench_gpu_tiny_runs_every_section(tmp_path):
    out = tmp_path / "tiny.json"
    done = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_gpu.py"), "--tiny", "--decisions=1", "--new-tokens", "6", "12",
                           "--sft-steps=1", "--target-tokens=8", "--grpo-tokens=4", f"--json={out}"],
                          capture_output=True, text=True, timeout=400, env=cli_env(tmp_path))
    assert done.returncode == 0, done.stderr[-4000:]
    figures = json.loads(out.read_text())
    assert figures["preset"] == "tiny" and figures["parameters"] > 0
    assert [d["new_tokens"] for d in figures["decisions"]] == [6, 12]
    for decision in figures["decisions"]:
        assert 0 < decision["prefill_s"] < decision["decision_s"] and decision["decode_tokens_per_s"] > 0
    assert figures["sft_step"]["step_s"] > 0 and math.isfinite(figures["sft_step"]["loss"])
    grpo = figures["grpo_step"]
    assert grpo["groups"] == "8 x 5" and 0 < grpo["generation_s"] < grpo["step_s"] and 0 < grpo["completion_length"] <= 4
