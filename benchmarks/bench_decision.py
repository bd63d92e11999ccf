"""Decision latency of the tiny MobileVLA model on this machine: KV cache against no cache, in one run.

A decision = encode the modalities (T RGB frames, a depth map, a point cloud) + generate a completion of
`--new-tokens` tokens (EOS disabled so every decision has the same length; a canonical CoT completion
is ~40-80 tokens with the tiny tokenizer). Prints p50 / p90 ms per decision, generated tokens/s and the
cache speed-up, plus the process CPU time and the load average (the machine may be shared).

    OMP_NUM_THREADS=1 python benchmarks/bench_decision.py --decisions 30 --new-tokens 64 --threads 1
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import time
from pathlib import Path

import torch

from lerobot_mobilevla.cli import docstring_parser
from lerobot_mobilevla.cot import DEFAULT_ACTIONS, build_user_prompt, format_completion
from lerobot_mobilevla.model import MobileVLAModel, load_tiny_tokenizer, tiny

FRAMES = 4  # RGB frames per prompt (a policy's num_frames)


def make_inputs(cfg, tokenizer, seed: int = 0) -> dict[str, torch.Tensor]:
    """One prompt (placeholders + the CoT contract's user prompt) with random modality tensors, batch 1."""
    counts = cfg.placeholder_counts(FRAMES)
    content = ("<image>" * counts["image"] + "<depth>" * counts["depth"] + "<points>" * counts["points"] + "\n"
               + build_user_prompt("go to the red cube and avoid the obstacle", DEFAULT_ACTIONS))
    text = tokenizer.apply_chat_template([{"role": "user", "content": content}], tokenize=False, add_generation_prompt=True)
    enc = tokenizer(text, return_tensors="pt", add_special_tokens=False)
    g = torch.Generator().manual_seed(seed)
    return {
        "input_ids": enc.input_ids,
        "attention_mask": enc.attention_mask,
        "pixel_values": torch.rand(1, FRAMES, 3, 128, 128, generator=g),
        "depth_values": torch.rand(1, 1, 128, 128, generator=g) * 5.0,
        "point_values": torch.randn(1, cfg.num_points, 3, generator=g) * 2.0,
    }


def time_decisions(model, inputs, n: int, new_tokens: int) -> dict[bool, tuple[list[float], list[float]]]:
    """Wall-clock and process CPU seconds of `n` decisions with and without the KV cache, alternated
    decision by decision so both see the same machine load (after one warm-up decision of each)."""
    times: dict[bool, tuple[list[float], list[float]]] = {True: ([], []), False: ([], [])}
    for i in range(n + 1):
        for use_cache in (True, False):
            start, start_cpu = time.perf_counter(), time.process_time()
            out = model.generate(**inputs, max_new_tokens=new_tokens, use_cache=use_cache, eos_token_id=-1)
            elapsed, elapsed_cpu = time.perf_counter() - start, time.process_time() - start_cpu
            assert out.shape[1] == inputs["input_ids"].shape[1] + new_tokens
            if i:
                times[use_cache][0].append(elapsed)
                times[use_cache][1].append(elapsed_cpu)
    return times


def _p(values_ms: list[float], q: float) -> float:
    ordered = sorted(values_ms)
    return round(ordered[min(len(ordered) - 1, round(q * (len(ordered) - 1)))], 1)


def summarise(times: tuple[list[float], list[float]], new_tokens: int) -> dict[str, float]:
    """p50 / p90 wall ms, tokens/s and decisions/s at the p50; CPU ms p50 (less sensitive to a busy machine)."""
    wall, cpu = times
    p50 = statistics.median(wall)
    return {"p50_ms": _p([t * 1000 for t in wall], 0.5), "p90_ms": _p([t * 1000 for t in wall], 0.9),
            "tokens_per_s": round(new_tokens / p50, 1), "decisions_per_s": round(1.0 / p50, 2),
            "cpu_p50_ms": _p([t * 1000 for t in cpu], 0.5)}


def main(argv: list[str] | None = None) -> dict:
    parser = docstring_parser(__doc__)
    parser.add_argument("--decisions", type=int, default=30)
    parser.add_argument("--new-tokens", type=int, default=64)
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, default=None, help="also write the result to this file")
    args = parser.parse_args(argv)

    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    tokenizer = load_tiny_tokenizer()
    cfg = tiny()
    model = MobileVLAModel(cfg).eval()
    inputs = make_inputs(cfg, tokenizer, args.seed)
    typical = len(tokenizer(format_completion("The cube is ahead on the left, so I walk forward and turn left.",
                                              0.5, 0.0, 0.35, "move"), add_special_tokens=False).input_ids) + 1
    result = {
        "machine": f"{platform.processor() or platform.machine()}, torch {torch.__version__}, {args.threads} thread(s)",
        "parameters": model.num_parameters(),
        "prompt_tokens": inputs["input_ids"].shape[1],
        "new_tokens": args.new_tokens,
        "typical_completion_tokens": typical,
        "decisions": args.decisions,
    }
    with torch.inference_mode():
        times = time_decisions(model, inputs, args.decisions, args.new_tokens)
    result["kv_cache"] = summarise(times[True], args.new_tokens)
    result["no_cache"] = summarise(times[False], args.new_tokens)
    result["cache_speedup_p50"] = round(result["no_cache"]["p50_ms"] / result["kv_cache"]["p50_ms"], 2)
    result["cache_speedup_cpu_p50"] = round(result["no_cache"]["cpu_p50_ms"] / result["kv_cache"]["cpu_p50_ms"], 2)
    result["load_average_1min"] = round(os.getloadavg()[0], 2)
    print(json.dumps(result, indent=2))
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return result


if __name__ == "__main__":
    main()
