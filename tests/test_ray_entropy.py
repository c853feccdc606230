"""The ray-weight entropy (framework/training/ray_entropy.py) against a per-ray evaluation of
its definition, its gradient against finite differences, and its extremes."""

import math

import torch

from framework.training.ray_entropy import weight_entropy_loss


def _direct(weights, rays, n_rays, min_opacity):
    total = 0.0
    for r in range(n_rays):
        w = weights[rays == r].tolist()
        opacity = sum(w)
        if w and opacity >= min_opacity:
            total -= sum(x / opacity * math.log(x / opacity) for x in w if x > 0)
    return total / n_rays


def _packed(seed=0):
    g = torch.Generator().manual_seed(seed)
    counts = torch.tensor([5, 0, 1, 7, 3, 4])
    rays = torch.repeat_interleave(torch.arange(6), counts)
    w = torch.rand(len(rays), generator=g, dtype=torch.float64) * 0.2 + 0.01
    w[rays == 5] *= 0.05  # a background ray: opacity below the mask
    return w, rays


def test_packed_form_equals_the_per_ray_definition():
    w, rays = _packed()
    got = weight_entropy_loss(w, rays, 6, min_opacity=0.1)
    assert math.isclose(got.item(), _direct(w, rays, 6, 0.1), rel_tol=1e-12)
    # the background ray counts once the mask is lowered
    assert weight_entropy_loss(w, rays, 6, min_opacity=0.0) > got


def test_gradient_matches_finite_differences():
    w, rays = _packed(1)
    assert torch.autograd.gradcheck(lambda x: weight_entropy_loss(x, rays, 6),
                                    (w.clone().requires_grad_(True),))


def test_extremes_one_sample_is_zero_uniform_is_log_n():
    rays = torch.zeros(8, dtype=torch.long)
    one = torch.zeros(8, dtype=torch.float64)
    one[3] = 0.9
    assert weight_entropy_loss(one, rays, 1) == 0
    uniform = torch.full((8,), 0.1, dtype=torch.float64)
    assert math.isclose(weight_entropy_loss(uniform, rays, 1).item(), math.log(8), rel_tol=1e-9)
    # sharper is cheaper: gradient descent concentrates the weight
    x = torch.full((8,), 0.1, dtype=torch.float64)
    x[2] = 0.3
    assert weight_entropy_loss(x, rays, 1) < weight_entropy_loss(uniform, rays, 1)
    assert weight_entropy_loss(torch.zeros(0), torch.zeros(0, dtype=torch.long), 4) == 0
