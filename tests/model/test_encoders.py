"""Encoder shapes and the properties of the PTv3-style serialisation."""

from __future__ import annotations

import pytest
import torch

from lerobot_mobilevla.model.encoders import (
    PointTransformerEncoder,
    pool_patch_tokens,
    serialisation_codes,
    zorder_codes,
)


def test_rgb_tower_tokens_per_frame(model, cfg):
    pixels = torch.rand(2, 3, 3, 80, 80)  # T=3 frames, a size other than image_size (resized)
    out = model.vision_tower(pixels)
    assert out.shape == (2, 3 * cfg.tokens_per_image, model.vision_tower.hidden_size)
    # frames are encoded independently and kept in order
    single = model.vision_tower(pixels[:, 1:2])
    torch.testing.assert_close(out[:, cfg.tokens_per_image : 2 * cfg.tokens_per_image], single[:, :cfg.tokens_per_image])


def test_rgb_tower_rejects_wrong_shapes(model):
    with pytest.raises(ValueError, match=r"pixel_values must be \(B, T, 3, H, W\)"):
        model.vision_tower(torch.rand(2, 3, 64, 64))  # no frame axis
    with pytest.raises(ValueError, match=r"got shape \(1, 2, 1, 64, 64\)"):
        model.vision_tower(torch.rand(1, 2, 1, 64, 64))  # one channel


def test_depth_tower_shape_and_invalid_depth(model, cfg):
    depth = torch.rand(2, 1, 48, 64) * 4.0
    out = model.depth_tower(depth)
    assert out.shape == (2, cfg.tokens_per_depth, model.depth_tower.hidden_size)
    holes = depth.clone()
    holes[:, :, :10] = float("nan")
    zeros = depth.clone()
    zeros[:, :, :10] = 0.0
    torch.testing.assert_close(model.depth_tower(holes), model.depth_tower(zeros))  # NaN = no return = 0 m
    with pytest.raises(ValueError, match=r"depth_values must be \(B, 1, H, W\)"):
        model.depth_tower(torch.rand(2, 3, 48, 48))


def test_point_encoder_shape_and_permutation_invariance(model, cfg):
    points = torch.rand(2, cfg.num_points, 3) * 4.0  # 5 cm voxels: distinct voxels, no ties in the codes
    out = model.point_encoder(points)
    assert out.shape == (2, cfg.tokens_per_points, model.point_encoder.hidden_size)
    shuffled = points[:, torch.randperm(cfg.num_points)]
    torch.testing.assert_close(model.point_encoder(shuffled), out, atol=1e-5, rtol=1e-4)


def test_point_encoder_bad_input(model, cfg):
    with pytest.raises(ValueError, match="divisible by patch_size"):
        model.point_encoder(torch.rand(1, cfg.num_points - 1, 3))
    bad = torch.rand(1, cfg.num_points, 3)
    bad[0, 3, 1] = float("inf")
    with pytest.raises(ValueError, match="point_values contains NaN or inf"):
        model.point_encoder(bad)


def test_zorder_codes_interleave_bits():
    grid = torch.tensor([[1, 0, 0], [0, 1, 0], [0, 0, 1], [3, 3, 3], [2, 0, 0]])
    assert zorder_codes(grid, bits=2, order="xyz").tolist() == [0b100, 0b010, 0b001, 0b111111, 0b100000]
    assert zorder_codes(grid, bits=2, order="yxz").tolist() == [0b010, 0b100, 0b001, 0b111111, 0b010000]


@pytest.mark.parametrize("order", ["z-xyz", "hilbert-xyz"])
def test_serialisation_is_spatially_local(order):
    """Sorted along the z-curve, consecutive points are much closer than in random order."""
    enc = PointTransformerEncoder({"patch_size": 16, "voxel_size": 0.05, "orders": [order]}, tokens_per_points=4)
    xyz = torch.rand(1, 1024, 3) * 5.0
    perm = enc.serialisation_orders(xyz)[0, 0]
    sorted_step = (xyz[0, perm[1:]] - xyz[0, perm[:-1]]).norm(dim=-1).mean()
    random_step = (xyz[0, 1:] - xyz[0, :-1]).norm(dim=-1).mean()
    assert sorted_step < 0.3 * random_step


def test_pool_patch_tokens():
    tokens = torch.arange(16.0).view(1, 16, 1)  # a 4x4 grid
    assert pool_patch_tokens(tokens, 4).flatten().tolist() == [2.5, 4.5, 10.5, 12.5]


def test_rgb_tower_select_layer(model):
    """select_layer=-2 (NaVILA's choice) reads the penultimate encoder layer, not the post-LN output."""
    from lerobot_mobilevla.model.encoders import RGBTower

    pixels = torch.rand(1, 2, 3, 64, 64)
    tower = RGBTower({}, 4, 64, model=model.vision_tower.vision_tower, select_layer=-2)
    hidden = model.vision_tower.vision_tower((pixels.flatten(0, 1) - 0.5) / 0.5, output_hidden_states=True).hidden_states[-2]
    torch.testing.assert_close(tower(pixels), pool_patch_tokens(hidden, 4).reshape(1, 8, -1))
    assert not torch.allclose(tower(pixels), model.vision_tower(pixels))


@pytest.mark.parametrize("order", ["hilbert-xyz", "hilbert-yxz", "hilbert-zxy"])
def test_hilbert_curve_visits_face_neighbours(order):
    """Every cell of a 8x8x8 grid once, each step to a face neighbour (the Hilbert property)."""
    bits = 3
    axis = torch.arange(2**bits)
    grid = torch.stack(torch.meshgrid(axis, axis, axis, indexing="ij"), dim=-1).reshape(-1, 3)
    codes = serialisation_codes(grid, bits, order)
    assert sorted(codes.tolist()) == list(range(8**3))
    path = grid[codes.argsort()]
    assert ((path[1:] - path[:-1]).abs().sum(dim=-1) == 1).all()


def test_unknown_serialisation_order_is_rejected():
    with pytest.raises(ValueError, match="serialisation order 'peano-xyz'"):
        serialisation_codes(torch.zeros(4, 3, dtype=torch.long), 2, "peano-xyz")
