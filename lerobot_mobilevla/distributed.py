"""The process group as both training stages see it: one process, or several under `accelerate launch` /
torchrun (DDP, gloo on CPU, NCCL on GPUs). Nothing here starts a group; Accelerate does.

- `world_size()`, `rank()`: the group's size and this process's rank (1 and 0 without a group).
- `global_sum(value)`: a detached tensor summed over the processes (the value itself in one process).
- `data_parallel_denominator(local)`: what a per-process loss divides by so that DDP's gradient average
  equals the one-process gradient of the whole global batch (a token mean over every process's tokens).
"""

from __future__ import annotations

import torch
from torch import Tensor


def _group_active() -> bool:
    return torch.distributed.is_available() and torch.distributed.is_initialized() and torch.distributed.get_world_size() > 1


def world_size() -> int:
    """Processes in the default group (1 without one)."""
    return torch.distributed.get_world_size() if _group_active() else 1


def rank() -> int:
    """This process's rank in the default group (0 without one)."""
    return torch.distributed.get_rank() if _group_active() else 0


def global_sum(value: Tensor) -> Tensor:
    """`value` (any shape, detached) summed over every process (a collective: all of them must call it)."""
    value = value.detach().clone()
    if _group_active():
        torch.distributed.all_reduce(value, op=torch.distributed.ReduceOp.SUM)
    return value


def data_parallel_denominator(local_count: Tensor) -> Tensor:
    """The normaliser of a token-mean loss under data parallelism: the global count divided by the world size.

    Each process returns `local_sum / (global_count / W)`; DDP averages the W gradients, so the update is
    the gradient of `sum over all processes / global_count`: exactly the one-process token mean of the
    global batch, however the tokens fall on the ranks. With one process it is `local_count` itself.
    Only for a loss that is backpropagated on every process (a collective)."""
    return global_sum(local_count) / world_size()
