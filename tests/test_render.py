"""Packed volume rendering against analytic answers, a dense reference and its extremes."""

import pytest
import torch
from torch.autograd import gradcheck

from framework.core.contracts import Samples
from framework.core.errors import InputError
from framework.rendering.compositing import composite, exclusive_cumsum, first_sample_index, transmittance


def packed(counts, dtype=torch.float64, seed=0):
    """Random packed samples: ``counts[r]`` contiguous, increasing intervals on ray ``r``."""
    g = torch.Generator().manual_seed(seed)
    ray_indices = torch.repeat_interleave(torch.arange(len(counts)), torch.tensor(counts))
    lengths = torch.rand(len(ray_indices), generator=g, dtype=dtype) * 0.2 + 0.01
    gaps = torch.rand(len(ray_indices), generator=g, dtype=dtype) * 0.05
    starts, ends, t = [], [], {}
    for i, r in enumerate(ray_indices.tolist()):
        s = t.get(r, 0.5) + gaps[i]
        starts.append(s)
        ends.append(s + lengths[i])
        t[r] = ends[-1]
    m = len(ray_indices)
    return Samples(positions=torch.zeros(m, 3, dtype=dtype),
                   t_starts=torch.stack(starts) if m else torch.zeros(0, dtype=dtype),
                   t_ends=torch.stack(ends) if m else torch.zeros(0, dtype=dtype),
                   ray_indices=ray_indices, n_rays=len(counts))


def dense_reference(sigma, rgb, samples, background):
    """Ray by ray with products of (1 - alpha): the textbook formula, no packing tricks."""
    out_rgb, out_opacity, out_depth = [], [], []
    for r in range(samples.n_rays):
        sel = samples.ray_indices == r
        delta = samples.t_ends[sel] - samples.t_starts[sel]
        alpha = 1 - torch.exp(-sigma[sel] * delta)
        trans = torch.cat([alpha.new_ones(1), torch.cumprod(1 - alpha, 0)[:-1]])
        w = trans * alpha
        mid = 0.5 * (samples.t_starts[sel] + samples.t_ends[sel])
        acc = w.sum()
        out_rgb.append((w[:, None] * rgb[sel]).sum(0) + (1 - acc) * background)
        out_opacity.append(acc)
        out_depth.append((w * mid).sum() / acc.clamp(min=1e-10))
    return torch.stack(out_rgb), torch.stack(out_opacity), torch.stack(out_depth)


def test_matches_dense_reference_with_empty_rays():
    samples = packed([3, 0, 5, 1, 0, 7])
    m = len(samples)
    sigma = torch.rand(m, dtype=torch.float64) * 20
    rgb = torch.rand(m, 3, dtype=torch.float64)
    bg = torch.tensor([0.2, 0.5, 0.9], dtype=torch.float64)
    out = composite(sigma, rgb, samples, bg)
    ref_rgb, ref_opacity, ref_depth = dense_reference(sigma, rgb, samples, bg)
    torch.testing.assert_close(out["rgb"], ref_rgb, atol=1e-12, rtol=0)
    torch.testing.assert_close(out["opacity"], ref_opacity, atol=1e-12, rtol=0)
    torch.testing.assert_close(out["depth"], ref_depth, atol=1e-12, rtol=0)
    for r in (1, 4):  # rays with zero samples show the background
        torch.testing.assert_close(out["rgb"][r], bg, atol=0, rtol=0)
        assert out["opacity"][r] == 0 and out["depth"][r] == 0


def test_constant_density_slab_matches_beer_lambert():
    """Any partition of a slab of density sigma and depth d transmits exp(-sigma d)."""
    edges = torch.tensor([1.0, 1.013, 1.2, 1.21, 1.5, 1.7, 1.71, 2.0])  # float32, uneven
    samples = Samples(torch.zeros(7, 3), edges[:-1], edges[1:], torch.zeros(7, dtype=torch.long), 1)
    sigma = torch.full((7,), 2.5)
    out = composite(sigma, torch.ones(7, 3), samples, 0.0)
    expected = torch.exp(torch.tensor(-2.5 * 1.0))
    assert abs(float(1 - out["opacity"][0]) - float(expected)) < 1e-6
    trans = transmittance(sigma * (edges[1:] - edges[:-1]), samples.ray_indices)
    torch.testing.assert_close(trans, torch.exp(-2.5 * (edges[:-1] - 1.0)), atol=1e-6, rtol=0)


def test_zero_density_is_transparent():
    samples = packed([4, 6])
    out = composite(torch.zeros(10, dtype=torch.float64), torch.rand(10, 3, dtype=torch.float64),
                    samples, 0.7)
    assert torch.count_nonzero(out["weights"]) == 0 and torch.count_nonzero(out["opacity"]) == 0
    torch.testing.assert_close(out["rgb"], torch.full((2, 3), 0.7, dtype=torch.float64))


@pytest.mark.parametrize("sigma_value,delta", [(1e6, 1e-9), (1e6, 0.1), (float("inf"), 0.1),
                                               (1e-30, 1e-9)])
def test_extremes_give_finite_values_and_gradients(sigma_value, delta):
    m = 6
    edges = 1.0 + delta * torch.arange(m + 1, dtype=torch.float32)
    samples = Samples(torch.zeros(m, 3), edges[:-1], edges[1:], torch.zeros(m, dtype=torch.long), 1)
    sigma = torch.full((m,), sigma_value, requires_grad=True)
    rgb = torch.rand(m, 3, requires_grad=True)
    out = composite(sigma, rgb, samples, 1.0)
    assert all(torch.isfinite(v).all() for v in out.values())
    assert float(out["opacity"].detach()[0]) <= 1 + 1e-6
    (out["rgb"].sum() + out["depth"].sum() + out["opacity"].sum()).backward()
    assert torch.isfinite(sigma.grad).all() and torch.isfinite(rgb.grad).all()


def test_weights_sum_at_most_one_on_random_packs():
    for seed in range(5):
        g = torch.Generator().manual_seed(seed)
        counts = torch.randint(0, 40, (30,), generator=g).tolist()
        samples = packed(counts, dtype=torch.float32, seed=seed)
        sigma = torch.rand(len(samples), generator=g) ** 4 * 10 ** torch.randint(
            -3, 6, (len(samples),), generator=g).float()
        out = composite(sigma, torch.rand(len(samples), 3, generator=g), samples)
        assert (out["opacity"] <= 1 + 1e-6).all() and (out["weights"] >= 0).all()


def test_long_pack_float32_keeps_per_ray_precision():
    """A million samples ahead of a ray must not cost its transmittance digits (the naive
    float32 global cumsum loses ~1e-1 here)."""
    n_before, n = 1_000_000, 50
    ray_indices = torch.cat([torch.zeros(n_before, dtype=torch.long),
                             torch.ones(n, dtype=torch.long)])
    tau = torch.cat([torch.full((n_before,), 3.0), torch.full((n,), 0.01)])
    excl = exclusive_cumsum(tau, ray_indices)[n_before:]
    torch.testing.assert_close(excl, 0.01 * torch.arange(n, dtype=torch.float32), atol=1e-6, rtol=0)


def test_first_sample_index_and_transmittance_with_depth_in_front():
    rays = torch.tensor([0, 0, 0, 2, 2, 5])
    assert first_sample_index(rays).tolist() == [0, 0, 0, 3, 3, 5]
    tau = torch.tensor([0.1, 20.0, 0.1, 0.1, 0.1, 50.0], dtype=torch.float64)
    whole = transmittance(tau, rays)
    torch.testing.assert_close(whole, torch.exp(-torch.tensor(
        [0.0, 0.1, 20.1, 0.0, 0.1, 0.0], dtype=torch.float64)))
    # the same ray marched in two rounds: the second starts behind the first's optical depth
    tail = transmittance(tau[1:3], rays[1:3], before=torch.full((2,), 0.1))
    torch.testing.assert_close(tail, whole[1:3])


def test_composite_gradients_match_finite_differences():
    samples = packed([3, 0, 4])
    sigma = (torch.rand(7, dtype=torch.float64) * 5).requires_grad_(True)
    rgb = torch.rand(7, 3, dtype=torch.float64, requires_grad=True)

    def f(sigma, rgb):
        out = composite(sigma, rgb, samples, 0.3)
        return out["rgb"], out["opacity"], out["depth"], out["weights"]

    assert gradcheck(f, (sigma, rgb), eps=1e-6, atol=1e-6)


def test_bad_inputs_raise_input_errors():
    samples = packed([2, 2])
    with pytest.raises(InputError, match="sigma"):
        composite(torch.ones(3, dtype=torch.float64), torch.rand(4, 3), samples)
    with pytest.raises(InputError, match="NaN"):
        composite(torch.tensor([1.0, float("nan"), 1.0, 1.0]), torch.rand(4, 3), samples)
    with pytest.raises(InputError, match=">= 0"):
        composite(-torch.ones(4), torch.rand(4, 3), samples)
    with pytest.raises(InputError, match="background"):
        composite(torch.ones(4), torch.rand(4, 3), samples, torch.ones(5))
