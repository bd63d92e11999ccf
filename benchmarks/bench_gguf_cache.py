"""Loading the small preset's LLM: straight from the GGUF file (transformers' reader: config, tokenizer, weights
dequantised) against the safetensors copy `model/navila.py: gguf_cache` makes once, in the same run.

Each load is timed in a fresh subprocess (one torch thread, so no load shares a process's caches with another),
`--repeats` times each, alternating; the copy is made first into a temporary `HF_HOME` (its conversion time and
size on disk are reported). The 1-minute load average is recorded: on a shared machine absolute times move with it.

    .venv/bin/python benchmarks/bench_gguf_cache.py [--repeats 3] [--json out.json]
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import tempfile
from pathlib import Path

from lerobot_mobilevla.cli import docstring_parser

LOAD = {
    "gguf": """
from transformers import AutoConfig, LlamaForCausalLM, PreTrainedTokenizerFast
AutoConfig.from_pretrained(D, gguf_file=F); PreTrainedTokenizerFast.from_pretrained(D, gguf_file=F)
LlamaForCausalLM.from_pretrained(D, gguf_file=F)""",
    "copy": """
from transformers import AutoConfig, AutoTokenizer, LlamaForCausalLM
from lerobot_mobilevla.model.navila import gguf_cache
C = str(gguf_cache(Path(D) / F))
AutoConfig.from_pretrained(C); AutoTokenizer.from_pretrained(C); LlamaForCausalLM.from_pretrained(C, use_safetensors=True)""",
}


def timed(kind: str, path: Path, env: dict[str, str]) -> float:
    """Seconds one subprocess takes to load the LLM the `kind` way, imports excluded."""
    code = (f"import time; from pathlib import Path; import torch, transformers\nD, F = {str(path.parent)!r}, {path.name!r}\n"
            f"t = time.perf_counter()\n{LOAD[kind]}\nprint(time.perf_counter() - t)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    return float(done.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = docstring_parser(__doc__)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()

    from lerobot_mobilevla.model.config import SMOLLM2_GGUF
    from lerobot_mobilevla.model.navila import gguf_file

    path = gguf_file(SMOLLM2_GGUF)
    with tempfile.TemporaryDirectory() as home:
        env = {**os.environ, "HF_HOME": home, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
        code = (f"import time; from pathlib import Path\nfrom lerobot_mobilevla.model.navila import gguf_cache\n"
                f"t = time.perf_counter(); gguf_cache(Path({str(path)!r})); print(time.perf_counter() - t)")
        convert_s = float(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                                         check=True).stdout.strip().splitlines()[-1])
        size_mb = sum(f.stat().st_size for f in Path(home).rglob("*") if f.is_file()) / 2**20
        loads: dict[str, list[float]] = {"gguf": [], "copy": []}
        load_before = os.getloadavg()[0]
        for _ in range(args.repeats):
            for kind in loads:
                loads[kind].append(timed(kind, path, env))
        load_after = os.getloadavg()[0]
    result = {"machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(), "gguf_file": str(path),
              "gguf_mb": path.stat().st_size / 2**20, "convert_once_s": convert_s, "copy_mb": size_mb,
              "load_s": loads, "load_average_1min": [load_before, load_after]}
    for kind, times in loads.items():
        print(f"{kind:5s} load: {min(times):.2f} s best, {sum(times) / len(times):.2f} s mean of {len(times)}")
    print(f"conversion once: {convert_s:.1f} s; copy {size_mb:.0f} MB (GGUF {result['gguf_mb']:.0f} MB); "
          f"load average {load_before:.1f} -> {load_after:.1f}")
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
