"""GPU figures of the paper preset at its real dimensions, random weights (built from the configs, bf16, no download).

    python benchmarks/bench_gpu.py --json gpu.json                  # on a CUDA device (about 18 GB of weights)
    python benchmarks/bench_gpu.py --tiny --json tiny.json          # the tiny preset on CPU (what the test runs)

Measures, each after a warm-up:
- per-decision latency: prefill + N new tokens with the KV cache (N = 60, the answer alone, and 250, with CoT;
  EOS off so every decision has N tokens), the prefill alone, decode tokens/s, and the memory-bound floor
  (bf16 weight bytes / `--bandwidth-gbs` per token) against the measured ms per token;
- one SFT step (LoRA r=16 on the LLM, gradient checkpointing, AdamW, `--sft-batch` samples of a full prompt
  and a 250-token target): time and peak memory;
- one GRPO step (`train_grpo`: 8 responses x 5 prompts, `--grpo-tokens` new tokens each, LoRA, the KL to the
  adapter-disabled reference, gradient checkpointing, micro-batches of `--micro-batch`): time, of it generation,
  peak memory;
- with `--scaling` (and two GPUs, or `--tiny` on CPU with gloo): the SFT step on 2 processes under
  `accelerate launch`, per-process batch as above, against the one-process step: samples/s and efficiency.

Peak memory is `torch.cuda.max_memory_allocated` per section on CUDA, the process's peak RSS so far on CPU. The
GRPO rewards read token ids only (random weights write no text): the tokenizer stand-in decodes ids to digits.
"""

from __future__ import annotations

import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

from lerobot_mobilevla.cli import docstring_parser
from lerobot_mobilevla.model import MobileVLAModel
from lerobot_mobilevla.model.config import paper, tiny
from lerobot_mobilevla.model.lora import apply_lora

FRAMES = 8  # RGB frames per prompt: NaVILA's 8 (the paper preset's num_frames)

PAPER_LORA = {"enabled": True, "r": 16, "alpha": 32, "dropout": 0.0}  # dropout off: steps repeat


class IdTokenizer:
    """What `train_grpo` reads from a tokenizer, for ids of a random-weight model: EOS, PAD, ids -> digits."""

    def __init__(self, eos_token_id: int, pad_token_id: int) -> None:
        self.eos_token_id, self.pad_token_id = eos_token_id, pad_token_id

    def batch_decode(self, ids: list[list[int]], skip_special_tokens: bool = True) -> list[str]:
        """Rows of ids (lists, as `decode_completions` passes them to a real tokenizer) -> "12 7 3" strings."""
        return [" ".join(str(int(t)) for t in row) for row in ids]


def build_model(tiny_mode: bool, device: torch.device, dtype: torch.dtype, seed: int = 0) -> MobileVLAModel:
    """The preset's network, random init, made directly on `device` in `dtype`, with LoRA on its LLM."""
    torch.manual_seed(seed)
    previous = torch.get_default_dtype()
    torch.set_default_dtype(dtype)
    try:
        with device:
            model = MobileVLAModel(tiny() if tiny_mode else paper())
    finally:
        torch.set_default_dtype(previous)
    apply_lora(model, PAPER_LORA)
    return model.to(device=device, dtype=dtype)


def prompt_inputs(model: MobileVLAModel, batch: int, text_tokens: int, device: torch.device, dtype: torch.dtype,
                  seed: int = 0) -> dict[str, torch.Tensor]:
    """A batch of full prompts: every modality's placeholders then `text_tokens` random text ids, random inputs."""
    cfg = model.config
    counts = cfg.placeholder_counts(FRAMES)
    g = torch.Generator().manual_seed(seed)
    text = torch.randint(1000 if cfg.llm["vocab_size"] > 2000 else 10, cfg.llm["vocab_size"] - 300, (batch, text_tokens), generator=g)
    ids = torch.cat([torch.full((batch, counts["image"]), cfg.image_token_id), torch.full((batch, counts["depth"]), cfg.depth_token_id),
                     torch.full((batch, counts["points"]), cfg.points_token_id), text], dim=1)
    return {
        "input_ids": ids.to(device), "attention_mask": torch.ones_like(ids).to(device),
        "pixel_values": torch.rand(batch, FRAMES, 3, cfg.image_size, cfg.image_size, generator=g).to(device, dtype),
        "depth_values": (torch.rand(batch, 1, cfg.depth_size, cfg.depth_size, generator=g) * 5.0).to(device, dtype),
        "point_values": (torch.randn(batch, cfg.num_points, 3, generator=g) * 2.0).to(device, dtype),
    }


class Section:
    """Wall time and peak memory (MiB) of a block: CUDA's peak allocation, or the process's peak RSS on CPU."""

    def __init__(self, device: torch.device) -> None:
        self.cuda = device.type == "cuda"

    def __enter__(self) -> Section:
        if self.cuda:
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
        self.start = time.perf_counter()
        return self

    def __exit__(self, *exc: object) -> None:
        if self.cuda:
            torch.cuda.synchronize()
        self.seconds = time.perf_counter() - self.start
        self.peak_mib = (torch.cuda.max_memory_allocated() if self.cuda else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024) / 2**20


def decision_latency(model: MobileVLAModel, inputs: dict, new_tokens: int, repeats: int, device: torch.device) -> dict:
    """Greedy decisions of `new_tokens` tokens (EOS off) with the KV cache: median seconds, prefill, tokens/s."""
    model.eval()

    def timed(n: int) -> list[float]:
        times = []
        for i in range(repeats + 1):
            with Section(device) as section:
                out = model.generate(**inputs, max_new_tokens=n, use_cache=True, eos_token_id=-1)
            assert out.shape[1] == inputs["input_ids"].shape[1] + n
            if i:
                times.append(section.seconds)
        return sorted(times)

    prefill = timed(1)[repeats // 2]
    with Section(device) as section:
        model.generate(**inputs, max_new_tokens=new_tokens, use_cache=True, eos_token_id=-1)
    total = timed(new_tokens)[repeats // 2]
    per_token = (total - prefill) / max(new_tokens - 1, 1)
    return {"new_tokens": new_tokens, "decision_s": total, "prefill_s": prefill, "decode_ms_per_token": 1e3 * per_token,
            "decode_tokens_per_s": 1.0 / per_token if per_token > 0 else None, "peak_mib": section.peak_mib}


def sft_step(model: MobileVLAModel, batch: int, target_tokens: int, steps: int, device: torch.device, dtype: torch.dtype,
             prepare=None) -> dict:
    """`steps` SFT steps (+1 warm-up) on prompts + `target_tokens` labelled tokens: median step s, peak memory."""
    inputs = prompt_inputs(model, batch, 100 + target_tokens, device, dtype, seed=1)
    labels = inputs["input_ids"].clone()
    labels[:, : labels.shape[1] - target_tokens] = -100
    model.llm.gradient_checkpointing_enable(gradient_checkpointing_kwargs={"use_reentrant": False})
    model.train()
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=1e-5)
    module, optimizer = (model, optimizer) if prepare is None else prepare(model, optimizer)
    times, peak = [], 0.0
    for i in range(steps + 1):
        with Section(device) as section:
            loss = module(**inputs, labels=labels).loss
            loss.backward()
            optimizer.step()
            optimizer.zero_grad(set_to_none=True)
        if i:
            times.append(section.seconds)
            peak = max(peak, section.peak_mib)
    model.llm.gradient_checkpointing_disable()
    return {"batch": batch, "target_tokens": target_tokens, "step_s": sorted(times)[len(times) // 2],
            "samples_per_s": batch / sorted(times)[len(times) // 2], "peak_mib": peak, "loss": float(loss.detach())}


def grpo_step(model: MobileVLAModel, new_tokens: int, micro_batch: int, device: torch.device, dtype: torch.dtype) -> dict:
    """Two `train_grpo` steps of 8 responses x 5 prompts (the first a warm-up): the second's time and peak memory."""
    from lerobot_mobilevla.rl.grpo import GRPOConfig, PromptBatch, freeze_all_but_adapters, train_grpo

    freeze_all_but_adapters(model)  # the reference = the adapter disabled
    inputs = prompt_inputs(model, 5, 100, device, dtype, seed=2)
    batch = PromptBatch(inputs, [f"prompt {i}" for i in range(5)], {})
    cfg = GRPOConfig(num_generations=8, samples_per_step=5, max_steps=2, max_completion_length=new_tokens,
                     micro_batch_size=micro_batch, learning_rate=1e-6, progress=False, log_every=0)
    eos = model.config.eos_token_id

    def even_share(prompts, completions, completion_ids, **_):  # varies within a group: advantages are non-zero
        return [sum(t % 2 == 0 for t in ids) / max(len(ids), 1) for ids in completion_ids]

    model.llm.gradient_checkpointing_enable(gradient_checkpointing_kwargs={"use_reentrant": False})
    with Section(device) as section:
        history = train_grpo(model, IdTokenizer(eos, model.config.pad_token_id), iter(lambda: batch, None), [even_share], cfg)
    model.llm.gradient_checkpointing_disable()
    last = history[-1]
    return {"groups": "8 x 5", "new_tokens": new_tokens, "micro_batch": micro_batch, "step_s": last["step_time_s"],
            "generation_s": last["generation_time_s"], "completion_length": last["completion_length"], "peak_mib": section.peak_mib}


def run_sft_worker(args) -> None:
    """One rank of the 2-process SFT scaling run (under `accelerate launch`); rank 0 writes `--json`."""
    from accelerate import Accelerator

    device, dtype = _device_dtype(args.tiny)
    accelerator = Accelerator(cpu=device.type == "cpu")
    model = build_model(args.tiny, accelerator.device, dtype)
    result = sft_step(model, args.sft_batch, args.target_tokens, args.sft_steps, accelerator.device, dtype, prepare=accelerator.prepare)
    if accelerator.is_main_process:
        Path(args.json).write_text(json.dumps({**result, "processes": accelerator.num_processes}))
    accelerator.wait_for_everyone()


def sft_scaling(args, one_process: dict) -> dict:
    """The SFT step on 2 processes (`accelerate launch --multi_gpu`: NCCL on 2 GPUs, gloo on CPU) against one."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "worker.json"
        cmd = [sys.executable, "-m", "accelerate.commands.launch", "--multi_gpu", "--num_processes=2", "--num_machines=1",
               "--dynamo_backend=no", "--mixed_precision=no", str(Path(__file__).resolve()), "--sft-worker", f"--json={out}",
               f"--sft-batch={args.sft_batch}", f"--target-tokens={args.target_tokens}", f"--sft-steps={args.sft_steps}",
               *(["--tiny"] if args.tiny else [])]
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=1800)
        if done.returncode != 0:
            raise SystemExit(f"the 2-process SFT run failed:\n{done.stderr[-3000:]}")
        two = json.loads(out.read_text())
    speed_one, speed_two = one_process["samples_per_s"], 2 * two["samples_per_s"]
    return {"processes": 2, "step_s": two["step_s"], "samples_per_s": speed_two, "one_process_samples_per_s": speed_one,
            "speedup": speed_two / speed_one, "efficiency": speed_two / (2 * speed_one), "peak_mib_rank0": two["peak_mib"]}


def _device_dtype(tiny_mode: bool) -> tuple[torch.device, torch.dtype]:
    if torch.cuda.is_available():
        return torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0))), torch.bfloat16
    if not tiny_mode:
        raise SystemExit("bench_gpu.py: no CUDA device; the paper preset needs one (use --tiny for the CPU check)")
    return torch.device("cpu"), torch.float32


def main(argv: list[str] | None = None) -> dict:
    parser = docstring_parser(__doc__)
    parser.add_argument("--tiny", action="store_true", help="the tiny preset (CPU allowed): checks that the script runs")
    parser.add_argument("--decisions", type=int, default=5, help="timed decisions per length (+1 warm-up)")
    parser.add_argument("--new-tokens", type=int, nargs="+", default=[60, 250], help="decision lengths (answer only, with CoT)")
    parser.add_argument("--sft-batch", type=int, default=2, help="samples per SFT step (per process)")
    parser.add_argument("--target-tokens", type=int, default=250, help="labelled tokens per SFT sample")
    parser.add_argument("--sft-steps", type=int, default=3, help="timed SFT steps (+1 warm-up)")
    parser.add_argument("--grpo-tokens", type=int, default=250, help="new tokens per GRPO response")
    parser.add_argument("--micro-batch", type=int, default=8, help="GRPO sequences per forward/backward")
    parser.add_argument("--bandwidth-gbs", type=float, default=3350.0, help="memory bandwidth for the floor (H100 SXM: 3350)")
    parser.add_argument("--scaling", action="store_true", help="also the 2-process SFT step (two GPUs, or --tiny on CPU)")
    parser.add_argument("--sft-worker", action="store_true", help=argparse_hidden())
    parser.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = parser.parse_args(argv)
    if args.sft_worker:
        run_sft_worker(args)
        return {}
    device, dtype = _device_dtype(args.tiny)
    model = build_model(args.tiny, device, dtype)
    weight_bytes = sum(p.numel() * p.element_size() for p in model.parameters())
    floor_ms = 1e3 * weight_bytes / (args.bandwidth_gbs * 1e9)
    inputs = prompt_inputs(model, 1, 100, device, dtype)
    results: dict = {
        "preset": "tiny" if args.tiny else "paper", "device": torch.cuda.get_device_name(device) if device.type == "cuda" else platform.processor() or "cpu",
        "dtype": str(dtype), "parameters": sum(p.numel() for p in model.parameters()), "weight_gib": weight_bytes / 2**30,
        "prompt_tokens": inputs["input_ids"].shape[1], "floor_ms_per_token": floor_ms, "torch_threads": torch.get_num_threads(),
    }
    with torch.no_grad():
        results["decisions"] = [decision_latency(model, inputs, n, args.decisions, device) for n in args.new_tokens]
    for decision in results["decisions"]:
        decision["x_floor"] = decision["decode_ms_per_token"] / floor_ms
    results["sft_step"] = sft_step(model, args.sft_batch, args.target_tokens, args.sft_steps, device, dtype)
    results["grpo_step"] = grpo_step(model, args.grpo_tokens, args.micro_batch, device, dtype)
    if args.scaling and (args.tiny or torch.cuda.device_count() >= 2):
        del model
        results["sft_scaling"] = sft_scaling(args, results["sft_step"])
    print(json.dumps(results, indent=2))
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    return results


def argparse_hidden() -> str:
    import argparse

    return argparse.SUPPRESS


if __name__ == "__main__":
    main()
