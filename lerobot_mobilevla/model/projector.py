"""Modality projectors into the LLM's embedding space: LLaVA's `mlp2x_gelu` and VILA / NaVILA's `mlp_downsample`."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F  # noqa: N812 (the torch convention)
from torch import nn

PROJECTOR_TYPES = ("mlp2x_gelu", "mlp_downsample")


def downsampled_tokens(grid_tokens: int) -> int:
    """Tokens `mlp_downsample` makes of one frame's `grid_tokens = s * s` patches: ceil(s / 2) ** 2 (27x27 -> 196)."""
    side = math.isqrt(grid_tokens)
    if side * side != grid_tokens:
        raise ValueError(f"mlp_downsample needs a square patch grid, got {grid_tokens} tokens")
    return ((side + 1) // 2) ** 2


class DownSampleBlock(nn.Module):
    """VILA's 2x2 token merge (no parameters): (N, s*s, C) -> (N, ceil(s/2)**2, 4C).

    An odd grid gets one zero row appended, then one zero column. With s' = ceil(s / 2), output token
    k = b * s' + a, a the row pair and b the column pair (column-pair-major), its vector
    concat(p[2a, 2b], p[2a, 2b+1], p[2a+1, 2b], p[2a+1, 2b+1]) (docs: NAVILA_CHECKPOINT.md section 5).
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n, t, c = x.shape
        side = math.isqrt(t)
        if side * side != t:
            raise ValueError(f"DownSampleBlock: expected a square patch grid per frame, got {t} tokens")
        x = x.reshape(n, side, side, c)
        if side % 2:  # zero row at the end of dim 1, then zero column at the end of dim 2 (VILA's flat_square)
            x = F.pad(x, (0, 0, 0, 0, 0, 1))
            x = F.pad(x, (0, 0, 0, 1))
            side += 1
        x = x.reshape(n, side, side // 2, 2 * c).permute(0, 2, 1, 3)
        return x.reshape(n, side // 2, side // 2, 4 * c).reshape(n, -1, 4 * c)


class MLPDownsampleProjector(nn.Module):
    """NaVILA's `mm_projector` (`mlp_downsample`), its state-dict names unchanged (`layers.1.*`, `layers.2.*`,
    `layers.4.*`): DownSampleBlock -> LayerNorm(4C) -> Linear(4C, D) -> GELU -> Linear(D, D).

    forward: `(B, T * grid_tokens, C)` (T frames, each a square grid) -> `(B, T * downsampled_tokens, D)`.
    """

    def __init__(self, in_features: int, out_features: int, grid_tokens: int):
        super().__init__()
        self.grid_tokens = grid_tokens
        self.layers = nn.Sequential(
            DownSampleBlock(), nn.LayerNorm(4 * in_features), nn.Linear(4 * in_features, out_features), nn.GELU(),
            nn.Linear(out_features, out_features),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, tokens, c = x.shape
        if tokens % self.grid_tokens:
            raise ValueError(f"mlp_downsample: {tokens} tokens are not whole frames of {self.grid_tokens} patches")
        return self.layers(x.reshape(-1, self.grid_tokens, c)).reshape(b, -1, self.layers[4].out_features)


def build_projector(in_features: int, out_features: int, projector_type: str = "mlp2x_gelu",
                    grid_tokens: int | None = None) -> nn.Module:
    """`mlp2x_gelu`: Linear(in, out) -> GELU -> Linear(out, out), (..., in) -> (..., out), LLaVA's keys
    (`0.*`, `2.*`); `mlp_downsample`: `MLPDownsampleProjector` (needs `grid_tokens`, patches per frame)."""
    if projector_type == "mlp_downsample":
        if grid_tokens is None:
            raise ValueError("projector_type 'mlp_downsample' needs grid_tokens (patches per frame)")
        return MLPDownsampleProjector(in_features, out_features, grid_tokens)
    if projector_type != "mlp2x_gelu":
        raise ValueError(f"projector_type must be one of {PROJECTOR_TYPES}, got {projector_type!r}")
    return nn.Sequential(nn.Linear(in_features, out_features), nn.GELU(), nn.Linear(out_features, out_features))
