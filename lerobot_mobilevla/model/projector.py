"""Modality projectors into the LLM's embedding space (LLaVA's `mlp2x_gelu`)."""

from __future__ import annotations

from torch import nn


def build_projector(in_features: int, out_features: int, projector_type: str = "mlp2x_gelu") -> nn.Sequential:
    """`mlp2x_gelu`: Linear(in, out) -> GELU -> Linear(out, out); maps (..., in) -> (..., out).

    The `nn.Sequential` layout gives LLaVA's keys (`0.weight`, `0.bias`, `2.weight`, `2.bias`).
    """
    if projector_type != "mlp2x_gelu":
        raise ValueError(f"projector_type must be 'mlp2x_gelu', got {projector_type!r}")
    return nn.Sequential(nn.Linear(in_features, out_features), nn.GELU(), nn.Linear(out_features, out_features))
