"""Hash encoding on the unit cube's faces, edges and corners, just outside it, and at the level
where the dense storage gives way to the hash table."""

import itertools

import pytest
import torch

from framework.core import registry
from framework.core.discovery import load_plugins

load_plugins()


def build(**cfg):
    base = dict(num_levels=3, features_per_level=2, log2_table_size=12, base_resolution=8,
                max_resolution=32)
    enc = registry.build("encoder", {"name": "hash", **base, **cfg}, in_dim=3).double()
    torch.nn.init.normal_(enc.embeddings)
    return enc


def cube_points():
    """The 8 corners, 12 edge midpoints, 6 face centres and the centre of the unit cube."""
    values = (0.0, 0.5, 1.0)
    return torch.tensor(list(itertools.product(values, repeat=3)), dtype=torch.float64)


def test_boundary_points_are_finite_with_finite_gradients():
    enc = build()
    x = cube_points().requires_grad_(True)
    y = enc(x)
    assert torch.isfinite(y).all()
    y.square().sum().backward()
    assert torch.isfinite(x.grad).all() and torch.isfinite(enc.embeddings.grad).all()


def test_the_faces_are_reached_continuously_from_inside():
    enc = build()
    x = cube_points()
    inward = x.clamp(1e-9, 1 - 1e-9)
    torch.testing.assert_close(enc(inward), enc(x), atol=1e-6, rtol=0)


@pytest.mark.parametrize("eps", [1e-12, 1e-3, 10.0])
def test_just_outside_clamps_or_zeroes(eps):
    clamp = build()
    zero = build(outside="zero")
    zero.load_state_dict(clamp.state_dict())
    x = cube_points()
    out = x + torch.where(x == 1, eps, torch.where(x == 0, -eps, 0.0))
    outside = (out < 0).any(1) | (out > 1).any(1)
    torch.testing.assert_close(clamp(out), clamp(x))
    assert torch.count_nonzero(zero(out)[outside]) == 0
    torch.testing.assert_close(zero(out)[~outside], clamp(x)[~outside])


def test_rows_stay_inside_their_level_at_the_dense_to_hashed_boundary():
    # T = 2^12 = 4096 = 16^3: the 15-cell level is exactly dense, the 16-cell one is hashed
    enc = build(num_levels=2, base_resolution=15, max_resolution=16)
    assert enc.resolutions == [15, 16] and enc.num_dense == 1
    x = torch.cat([cube_points(), torch.rand(500, 3, dtype=torch.float64)])
    rows, _ = enc.level_indices(x)
    sizes = [16 ** 3, 4096]
    for level, (offset, size) in enumerate(zip(enc._offsets.tolist(), sizes)):
        r = rows[:, level]
        assert (r >= offset).all() and (r < offset + size).all()
    n = 15
    grid = torch.stack(torch.meshgrid(*[torch.arange(n + 1)] * 3, indexing="ij"), -1)
    dense, _ = enc.level_indices(grid.reshape(-1, 3).double() / n)
    assert len(dense[:, 0].unique()) == (n + 1) ** 3  # every vertex of the dense level, once
    assert enc.embeddings.shape[0] == sum(sizes)
