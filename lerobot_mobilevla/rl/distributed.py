"""The GRPO stage on several processes (`accelerate launch`): what `train_grpo` and the stage ask of them.

    accelerate launch --multi_gpu --num_processes 2 -m lerobot_mobilevla.rl.stage --policy-path=... (as one process)

`processes_from_environment()` gives `SingleProcess` (the plain loop, unchanged) or, under `accelerate launch`
/ torchrun (WORLD_SIZE > 1), `AcceleratedProcesses` over an `accelerate.Accelerator`:

- the step's groups are split by rank: every rank draws the same global batch of `samples_per_step` prompts
  (or episode starts) from the run's seed and keeps its own contiguous share (`share_of`; B must divide by
  the world size), so the global batch is the one-process run's; sampling is seeded per rank (`seed_for`:
  rank 0 keeps the run's seed), so a run repeats;
- the rewards are gathered before the advantages (group statistics stay per group, the logged means and
  `scale_rewards="batch"` cover the global batch), and the loss's normaliser is the global batch's
  (`distributed.data_parallel_denominator`), so Accelerate's gradient average is the one-process gradient;
- only the trained module is prepared (DDP / DeepSpeed / FSDP through the launch config); the frozen
  reference (the adapter disabled, or the frozen copy) and generation use the unwrapped model;
- rank 0 alone writes checkpoints, logs and the summary (`is_main`, `save`: the others wait for it).
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterator
from typing import Any

import torch
from torch import Tensor, nn

from lerobot_mobilevla.distributed import data_parallel_denominator

#: Seed offset between ranks (rank r samples from `seed + r * RANK_SEED_STRIDE`; a resumed run's seed grows by
#: its steps, so the streams of the ranks never meet for runs under a million steps).
RANK_SEED_STRIDE = 1_000_003


class SingleProcess:
    """One process: the plain loop (what `train_grpo` does without `processes`)."""

    rank, world_size, is_main = 0, 1, True
    device: torch.device | None = None

    def prepare(self, model: nn.Module, optimizer: torch.optim.Optimizer) -> tuple[nn.Module, torch.optim.Optimizer]:
        return model, optimizer

    def seed_for(self, seed: int) -> int:
        return seed

    def backward(self, loss: Tensor) -> None:
        loss.backward()

    def no_sync(self, module: nn.Module) -> contextlib.AbstractContextManager:
        return contextlib.nullcontext()

    def clip_grad_norm_(self, params: list[nn.Parameter], max_norm: float) -> Tensor:
        return torch.nn.utils.clip_grad_norm_(params, max_norm)

    def gather(self, values: Tensor) -> Tensor:
        return values

    def denominator(self, local_count: float) -> float:
        return local_count

    def mean(self, value: float) -> float:
        return value

    def total(self, value: float) -> float:
        return value

    def save(self, save_fn: Callable[[int], None], step: int) -> None:
        save_fn(step)


class AcceleratedProcesses(SingleProcess):
    """Several processes through `accelerate.Accelerator` (DDP with gloo on CPU, NCCL on GPUs, or the launch
    config's DeepSpeed / FSDP)."""

    def __init__(self, accelerator: Any) -> None:
        self.accelerator = accelerator
        self.rank, self.world_size = accelerator.process_index, accelerator.num_processes
        self.is_main, self.device = accelerator.is_main_process, accelerator.device

    def prepare(self, model: nn.Module, optimizer: torch.optim.Optimizer) -> tuple[nn.Module, torch.optim.Optimizer]:
        return self.accelerator.prepare(model, optimizer)

    def seed_for(self, seed: int) -> int:
        return seed + self.rank * RANK_SEED_STRIDE

    def backward(self, loss: Tensor) -> None:
        self.accelerator.backward(loss)

    def no_sync(self, module: nn.Module) -> contextlib.AbstractContextManager:
        return self.accelerator.no_sync(module)

    def clip_grad_norm_(self, params: list[nn.Parameter], max_norm: float) -> Tensor:
        return self.accelerator.clip_grad_norm_(params, max_norm)

    def gather(self, values: Tensor) -> Tensor:
        """(R, ...) per rank -> (world_size * R, ...) in rank order (every rank the same shape)."""
        return self.accelerator.gather(values.to(self.device)).cpu()

    def denominator(self, local_count: float) -> float:
        return float(data_parallel_denominator(torch.tensor(float(local_count), device=self.device)))

    def mean(self, value: float) -> float:
        """A per-rank number averaged over the ranks (the global loss: each rank's is its share over the global count)."""
        return float(self.accelerator.reduce(torch.tensor(float(value), device=self.device), reduction="mean"))

    def total(self, value: float) -> float:
        """A per-rank count or sum summed over the ranks."""
        return float(self.accelerator.reduce(torch.tensor(float(value), device=self.device), reduction="sum"))

    def save(self, save_fn: Callable[[int], None], step: int) -> None:
        if self.is_main:
            save_fn(step)
        self.accelerator.wait_for_everyone()


def launched() -> bool:
    """Whether this process is one of several started by `accelerate launch` / torchrun."""
    return int(os.environ.get("WORLD_SIZE", "1")) > 1


def processes_from_environment(device: str | None = None) -> SingleProcess:
    """`AcceleratedProcesses` when launched on several processes, else `SingleProcess`. As lerobot-train does:
    `device="cpu"` (or no CUDA) keeps Accelerate on the CPU (gloo), and its DDP is told `find_unused_parameters=True`."""
    if not launched():
        return SingleProcess()
    from accelerate import Accelerator
    from accelerate.utils import DistributedDataParallelKwargs

    cpu = device == "cpu" or (device is None and not torch.cuda.is_available())
    return AcceleratedProcesses(Accelerator(cpu=cpu, kwargs_handlers=[DistributedDataParallelKwargs(find_unused_parameters=True)]))


def share_bounds(batch_size: int, processes: SingleProcess) -> slice:
    """This rank's contiguous rows of a global batch of `batch_size` (ValueError unless it divides evenly)."""
    if batch_size % processes.world_size:
        raise ValueError(f"grpo samples_per_step={batch_size}: expected a multiple of the {processes.world_size} processes "
                         "(each rank takes an equal share of the step's groups)")
    per_rank = batch_size // processes.world_size
    return slice(processes.rank * per_rank, (processes.rank + 1) * per_rank)


def share_of(batch: Any, processes: SingleProcess) -> Any:
    """This rank's share of a `PromptBatch` (model input tensors, prompts, reward columns; B rows each)."""
    rows = share_bounds(len(batch.prompts), processes)
    inputs = {key: value[rows] for key, value in batch.model_inputs.items()}
    return type(batch)(inputs, batch.prompts[rows], {key: list(values)[rows] for key, values in batch.reward_columns.items()})


def shared_source(source: Any, processes: SingleProcess) -> Iterator[Any]:
    """A `PromptSource` of global batches -> this rank's shares (the source itself in one process)."""
    if processes.world_size == 1:
        yield from source
        return
    for batch in source:
        yield share_of(batch, processes)


def shared_frames(to_batch: Callable[[list], Any], processes: SingleProcess) -> Callable[[list], Any]:
    """`FramePromptSource`'s `to_batch` that preprocesses only this rank's share of the global frames."""
    if processes.world_size == 1:
        return to_batch
    return lambda frames: to_batch(frames[share_bounds(len(frames), processes)])
