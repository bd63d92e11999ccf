"""GRPO figures (issue #5, section 5): (a) our step time against TRL's `GRPOTrainer`, (b) batched group
generation against one response at a time.

(a) Both trainers get the same random-init tiny Llama (the tiny preset's LLM size) with the same LoRA, the
same prompts, `num_generations` responses of exactly `completion_length` tokens (`min_new_tokens`), beta,
epsilon, learning rate and loss type, in one process; a step = generation + rewards + reference + update.
The two run alternately (`--rounds`) so that load from other processes hits both; the figures are the
median wall and CPU (process) time between step ends, after one warm-up step; both loops are timed the
same way (TRL through a callback, ours through `save_fn`, called every step). (b) `generate_groups` (one `generate` call with
`num_return_sequences`) against a loop of single-response `generate` calls, same prompts and lengths.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_grpo.py            # defaults: 5 prompts x 8, 32 tokens
    .venv/bin/python benchmarks/bench_grpo.py --steps 4 --rounds 1 --json out.json

Runs offline: nothing is downloaded (random init, the shipped tiny tokenizer).
"""

from __future__ import annotations

import json
import statistics
import tempfile
import time
from pathlib import Path

import torch
from peft import LoraConfig, get_peft_model
from transformers import LlamaConfig, LlamaForCausalLM, TrainerCallback

from lerobot_mobilevla.cli import docstring_parser
from lerobot_mobilevla.model.tokenizer import load_tiny_tokenizer
from lerobot_mobilevla.rl.grpo import (
    FramePromptSource,
    GRPOConfig,
    generate_groups,
    text_prompt_batcher,
    train_grpo,
)

INSTRUCTIONS = [
    "go to the red cube",
    "crawl under the bar",
    "go through the green rectangle tunnel",
    "unload the ball into the green traybox",
    "distinguish letter a",
    "go to the sofa and avoid the obstacle",
]
LORA_TARGETS = ["q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj"]


def tiny_llm(tokenizer, seed: int = 0) -> LlamaForCausalLM:
    """The tiny preset's LLM size (hidden 128, 4 layers), random init."""
    torch.manual_seed(seed)
    config = LlamaConfig(
        vocab_size=len(tokenizer), hidden_size=128, intermediate_size=256, num_hidden_layers=4,
        num_attention_heads=4, num_key_value_heads=2, max_position_embeddings=1024, tie_word_embeddings=True,
        pad_token_id=tokenizer.pad_token_id, bos_token_id=tokenizer.bos_token_id, eos_token_id=tokenizer.eos_token_id,
    )
    return LlamaForCausalLM(config)


def lora_config() -> LoraConfig:
    return LoraConfig(r=16, lora_alpha=32, target_modules=LORA_TARGETS, task_type="CAUSAL_LM")


def prompts(tokenizer, n: int) -> list[str]:
    chats = [[{"role": "user", "content": INSTRUCTIONS[i % len(INSTRUCTIONS)]}] for i in range(n)]
    return [tokenizer.apply_chat_template(c, tokenize=False, add_generation_prompt=True) for c in chats]


def token_share_reward(prompts, completions, completion_ids=None, **_):
    """A cheap reward with spread: the share of characters that are letters."""
    return [sum(ch.isalpha() for ch in c) / max(len(c), 1) for c in completions]


def ours_step_times(tokenizer, args) -> StepClock:
    model = get_peft_model(tiny_llm(tokenizer), lora_config())
    rows = [{"prompt": p} for p in prompts(tokenizer, args.prompts)]
    source = FramePromptSource(rows, text_prompt_batcher(tokenizer), samples_per_step=args.prompts, seed=0)
    cfg = GRPOConfig(
        num_generations=args.generations, samples_per_step=args.prompts, max_steps=args.steps + 1,
        max_completion_length=args.completion_length, generation_kwargs={"min_new_tokens": args.completion_length},
        learning_rate=1e-6, beta=0.04, epsilon=0.2, loss_type="dapo", progress=False, log_every=0, save_steps=1,
    )
    clock = StepClock()
    history = train_grpo(model, tokenizer, source, [token_share_reward], cfg, save_fn=clock.tick)
    assert all(h["completion_length"] == args.completion_length for h in history), "completion length differs"
    return clock


class StepClock(TrainerCallback):
    """Wall and CPU (process) seconds between consecutive step ends; CPU time is steadier on a shared box.

    A TRL callback (`on_train_begin` / `on_step_end`) and, through `tick`, our loop's `save_fn`.
    """

    def __init__(self) -> None:
        self.wall: list[float] = []
        self.cpu: list[float] = []
        self.start()

    def start(self) -> None:
        self._wall, self._cpu = time.perf_counter(), time.process_time()

    def tick(self, *_: object) -> None:
        wall, cpu = time.perf_counter(), time.process_time()
        self.wall.append(wall - self._wall)
        self.cpu.append(cpu - self._cpu)
        self._wall, self._cpu = wall, cpu

    def on_train_begin(self, args, state, control, **kwargs):
        self.start()

    def on_step_end(self, args, state, control, **kwargs):
        self.tick()


def trl_step_times(tokenizer, args) -> StepClock:
    from datasets import Dataset
    from trl import GRPOConfig as TRLGRPOConfig, GRPOTrainer

    n_completions = args.prompts * args.generations
    dataset = Dataset.from_dict({"prompt": prompts(tokenizer, args.prompts) * (args.steps + 1)})
    with tempfile.TemporaryDirectory() as out:
        trl_args = TRLGRPOConfig(
            output_dir=out, report_to=[], use_cpu=True, bf16=False, fp16=False, save_strategy="no",
            per_device_train_batch_size=n_completions, gradient_accumulation_steps=1,
            num_generations=args.generations, max_completion_length=args.completion_length,
            generation_kwargs={"min_new_tokens": args.completion_length}, temperature=1.0,
            learning_rate=1e-6, beta=0.04, epsilon=0.2, loss_type="dapo", max_steps=args.steps + 1,
            logging_steps=1, disable_tqdm=True, dataloader_num_workers=0, seed=0,
        )
        clock = StepClock()
        trainer = GRPOTrainer(
            model=tiny_llm(tokenizer), reward_funcs=[token_share_reward], args=trl_args, train_dataset=dataset,
            processing_class=tokenizer, peft_config=lora_config(), callbacks=[clock],
        )
        trainer.train()
        lengths = [e["completions/mean_length"] for e in trainer.state.log_history if "completions/mean_length" in e]
        assert all(abs(x - args.completion_length) < 1e-6 for x in lengths), f"TRL completion lengths {lengths}"
    return clock


def generation_times(tokenizer, args) -> dict[str, float]:
    """Seconds for one group batch (prompts x generations): one `generate` call vs one response at a time."""
    model = get_peft_model(tiny_llm(tokenizer), lora_config())
    batch = text_prompt_batcher(tokenizer)([{"prompt": p} for p in prompts(tokenizer, args.prompts)])
    cfg = GRPOConfig(
        num_generations=args.generations, samples_per_step=args.prompts, max_completion_length=args.completion_length,
        generation_kwargs={"min_new_tokens": args.completion_length},
    )
    generate_groups(model, tokenizer, batch, cfg)  # warm-up
    t0 = time.perf_counter()
    generate_groups(model, tokenizer, batch, cfg)
    batched = time.perf_counter() - t0

    ids, mask = batch.model_inputs["input_ids"], batch.model_inputs["attention_mask"]
    t0 = time.perf_counter()
    with torch.no_grad():
        for i in range(args.prompts):
            keep = mask[i].bool()  # the prompt without its left padding
            for _ in range(args.generations):
                model.generate(
                    input_ids=ids[i : i + 1, keep], attention_mask=mask[i : i + 1, keep], do_sample=True,
                    temperature=1.0, top_k=0, max_new_tokens=args.completion_length,
                    min_new_tokens=args.completion_length, pad_token_id=tokenizer.pad_token_id,
                    eos_token_id=tokenizer.eos_token_id,
                )
    one_at_a_time = time.perf_counter() - t0
    return {"batched_s": batched, "one_at_a_time_s": one_at_a_time, "speedup": one_at_a_time / batched}


def main(argv: list[str] | None = None) -> dict:
    parser = docstring_parser(__doc__)
    parser.add_argument("--prompts", type=int, default=5, help="prompts per step (paper: 5)")
    parser.add_argument("--generations", type=int, default=8, help="responses per prompt (paper: 8)")
    parser.add_argument("--completion-length", type=int, default=32, help="tokens per response")
    parser.add_argument("--steps", type=int, default=5, help="measured steps per trainer per round (+1 warm-up)")
    parser.add_argument("--rounds", type=int, default=2, help="alternations ours / TRL")
    parser.add_argument("--threads", type=int, default=1, help="torch.set_num_threads (1: steady on a shared 2-core box)")
    parser.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    tokenizer = load_tiny_tokenizer()

    times = {"ours": {"wall": [], "cpu": []}, "trl": {"wall": [], "cpu": []}}
    round_ratios = {"wall": [], "cpu": []}
    for _ in range(args.rounds):
        clocks = {"ours": ours_step_times(tokenizer, args), "trl": trl_step_times(tokenizer, args)}
        for kind in ("wall", "cpu"):
            measured = {name: getattr(clock, kind)[1:] for name, clock in clocks.items()}  # drop the warm-up step
            round_ratios[kind].append(statistics.median(measured["ours"]) / statistics.median(measured["trl"]))
            for name in measured:
                times[name][kind] += measured[name]
    gen = generation_times(tokenizer, args)
    median = {name: {kind: statistics.median(v) for kind, v in by_kind.items()} for name, by_kind in times.items()}
    result = {
        "setup": {k: v for k, v in vars(args).items() if k != "json"} | {"torch_threads": torch.get_num_threads()},
        "step_time_median_s": median,
        "step_time_ratio_ours_over_trl": {kind: median["ours"][kind] / median["trl"][kind] for kind in ("wall", "cpu")},
        "step_time_ratio_per_round": round_ratios,
        "step_times_s": times,
        "generation": gen,
    }
    ratio = result["step_time_ratio_ours_over_trl"]
    print(
        f"GRPO step ({args.prompts} prompts x {args.generations} responses x {args.completion_length} tokens), "
        f"median over {args.rounds} x {args.steps} steps: ours {median['ours']['wall']:.3f} s wall / "
        f"{median['ours']['cpu']:.3f} s CPU, TRL GRPOTrainer {median['trl']['wall']:.3f} s wall / "
        f"{median['trl']['cpu']:.3f} s CPU; ratio ours/TRL {ratio['wall']:.2f} wall, {ratio['cpu']:.2f} CPU "
        f"(target <= 1.0; per round CPU {', '.join(f'{r:.2f}' for r in round_ratios['cpu'])})\n"
        f"group generation: batched {gen['batched_s']:.3f} s, one at a time {gen['one_at_a_time_s']:.3f} s, "
        f"speed-up {gen['speedup']:.1f}x (target >= 4x)"
    )
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
