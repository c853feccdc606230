"""The O(n) distortion loss against its direct O(n^2) definition, values and gradients."""

import torch

from framework.training.distortion import distortion_loss


def _direct(weights, t0, t1, rays, n_rays):
    total = weights.new_zeros(())
    mid = 0.5 * (t0 + t1)
    for r in range(n_rays):
        sel = rays == r
        w, m, d = weights[sel], mid[sel], (t1 - t0)[sel]
        total = total + (w[:, None] * w[None, :] * (m[:, None] - m[None, :]).abs()).sum() + \
            (w ** 2 * d).sum() / 3.0
    return total / n_rays


def _packed(seed=0):
    g = torch.Generator().manual_seed(seed)
    counts = torch.tensor([5, 0, 1, 7, 3])
    rays = torch.repeat_interleave(torch.arange(5), counts)
    t0 = torch.cat([torch.sort(torch.rand(int(c), generator=g, dtype=torch.float64))[0]
                    for c in counts])
    t1 = t0 + 0.01 * torch.rand(len(t0), generator=g, dtype=torch.float64)
    w = torch.rand(len(t0), generator=g, dtype=torch.float64) * 0.3
    return w, t0, t1, rays


def test_linear_form_equals_the_double_sum():
    w, t0, t1, rays = _packed()
    assert torch.allclose(distortion_loss(w, t0, t1, rays, 5), _direct(w, t0, t1, rays, 5))


def test_gradients_equal_the_double_sums():
    w, t0, t1, rays = _packed(1)
    a = w.clone().requires_grad_(True)
    b = w.clone().requires_grad_(True)
    distortion_loss(a, t0, t1, rays, 5).backward()
    _direct(b, t0, t1, rays, 5).backward()
    assert torch.allclose(a.grad, b.grad)


def test_a_single_thin_surface_costs_less_than_a_floater_and_a_surface():
    t0 = torch.tensor([0.30, 0.50], dtype=torch.float64)
    t1 = t0 + 0.01
    rays = torch.zeros(2, dtype=torch.long)
    sharp = distortion_loss(torch.tensor([0.0, 1.0], dtype=torch.float64), t0, t1, rays, 1)
    split = distortion_loss(torch.tensor([0.5, 0.5], dtype=torch.float64), t0, t1, rays, 1)
    assert sharp < split
    assert distortion_loss(torch.zeros(0), torch.zeros(0), torch.zeros(0),
                           torch.zeros(0, dtype=torch.long), 4) == 0
