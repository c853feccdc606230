"""Warp packed compositor (framework/kernels/composite_warp.py) against framework.rendering.compositing.composite:
outputs and gradients, the stability suite's extremes (sigma 0 / 1e6 / 1e30 / inf, delta -> 0,
rays without samples, M = 0), input errors, gradcheck in float64, CPU thread split."""

import pytest
import torch
from torch.autograd import gradcheck

from framework.rendering import compositing as render
from framework.core.contracts import Samples
from framework.core.errors import InputError
from framework.kernels import composite_warp as kernel
from framework.kernels.composite_warp import composite_warp


def pack(seed=0, n_rays=60, max_samples=7, dtype=torch.float32):
    """A random pack with empty rays among full ones: sigma, rgb, t_starts, t_ends, rays."""
    g = torch.Generator().manual_seed(seed)
    counts = torch.randint(0, max_samples, (n_rays,), generator=g)
    counts[:3] = 0  # the first rays, and others at random, have no samples
    ray_indices = torch.repeat_interleave(torch.arange(n_rays), counts)
    m = len(ray_indices)
    t_starts = torch.rand(m, generator=g, dtype=dtype) * 3
    t_ends = t_starts + torch.rand(m, generator=g, dtype=dtype) * 0.05
    sigma = torch.rand(m, generator=g, dtype=dtype) * 30
    rgb = torch.rand(m, 3, generator=g, dtype=dtype)
    return sigma, rgb, t_starts, t_ends, ray_indices, n_rays


def reference(sigma, rgb, t_starts, t_ends, ray_indices, n_rays, background=0.0):
    samples = Samples(positions=t_starts.new_zeros(len(t_starts), 3), t_starts=t_starts,
                      t_ends=t_ends, ray_indices=ray_indices, n_rays=n_rays)
    return render.composite(sigma, rgb, samples, background)


def loss(out):
    """Every output contributes, so every backward path is exercised."""
    return ((out["rgb"] - 0.3) ** 2).sum() + 0.7 * out["opacity"].sum() \
        + 0.05 * out["depth"].sum() + (out["weights"] ** 2).sum()


def check(sigma, rgb, t_starts, t_ends, ray_indices, n_rays, background=0.0, atol=1e-5):
    """Kernel outputs vs the reference in float32, gradients vs the reference's autograd in
    float64 (the reference's own float32 rounding is not the yardstick)."""
    s, c = sigma.clone().requires_grad_(True), rgb.clone().requires_grad_(True)
    out = composite_warp(s, c, t_starts, t_ends, ray_indices, n_rays, background)
    ref = reference(sigma, rgb, t_starts, t_ends, ray_indices, n_rays, background)
    for key in ("rgb", "opacity", "depth", "weights"):
        assert out[key].dtype == ref[key].dtype
        torch.testing.assert_close(out[key], ref[key], atol=atol, rtol=0, msg=key)
    if len(sigma):
        s64 = sigma.double().requires_grad_(True)
        c64 = rgb.double().requires_grad_(True)
        bg = background.double() if torch.is_tensor(background) else background
        want = torch.autograd.grad(loss(reference(s64, c64, t_starts.double(), t_ends.double(),
                                                  ray_indices, n_rays, bg)), [s64, c64])
        got = torch.autograd.grad(loss(out), [s, c])
        for a, b, name in zip(got, want, ("d sigma", "d rgb")):
            torch.testing.assert_close(a.double(), b, atol=atol, rtol=1e-5, msg=name)
    return out


def test_matches_the_reference_with_empty_rays_and_each_background():
    sigma, rgb, t0, t1, rays, n = pack()
    for background in (0.0, torch.tensor([0.2, 0.5, 1.0]), torch.rand(n, 3)):
        out = check(sigma, rgb, t0, t1, rays, n, background)
    empty = torch.ones(n, dtype=torch.bool)
    empty[rays] = False
    assert empty[:3].all() and torch.count_nonzero(out["opacity"][empty]) == 0


@pytest.mark.parametrize("value", [0.0, 1e6, 1e30, float("inf")])
def test_extreme_densities(value):
    sigma, rgb, t0, t1, rays, n = pack(1)
    sigma[::3] = value  # a third of the samples, front ones included
    out = check(sigma, rgb, t0, t1, rays, n, 0.5)
    assert torch.isfinite(out["rgb"]).all() and torch.isfinite(out["depth"]).all()
    assert (out["opacity"] <= 1 + 1e-6).all()


@pytest.mark.parametrize("delta", [0.0, 1e-30, 1e-12, 1e-7, -1e-3])
def test_vanishing_and_reversed_intervals(delta):
    sigma, rgb, t0, t1, rays, n = pack(2)
    t1 = t0.clone()
    t1[::2] += delta  # every other interval shrinks to (almost) nothing, or is reversed
    sigma[::4] = float("inf")  # inf * 0 must stay transparent, not NaN
    out = check(sigma, rgb, t0, t1 + torch.where(torch.arange(len(t0)) % 2 == 1, 0.01, 0.0),
                rays, n)
    assert torch.isfinite(out["weights"]).all()


def test_tiny_thickness_keeps_relative_precision():
    """alpha = -expm1(-tau) without cancellation: a weight of 1e-9 is 1e-9, not 0 or 1.19e-7."""
    t0 = torch.zeros(1)
    out = composite_warp(torch.tensor([1e-9]), torch.ones(1, 3), t0, t0 + 1,
                         torch.zeros(1).long(), 1)
    torch.testing.assert_close(out["weights"], torch.tensor([1e-9]), atol=0, rtol=1e-6)


def test_no_samples_and_no_rays():
    zero = torch.zeros(0)
    rays = torch.zeros(0, dtype=torch.long)
    out = check(zero, torch.zeros(0, 3), zero, zero, rays, 4, torch.tensor([0.1, 0.2, 0.3]))
    torch.testing.assert_close(out["rgb"], torch.tensor([[0.1, 0.2, 0.3]]).expand(4, 3))
    sigma = torch.zeros(0, requires_grad=True)
    out = composite_warp(sigma, torch.zeros(0, 3), zero, zero, rays, 0)
    assert out["rgb"].shape == (0, 3) and out["weights"].shape == (0,)
    out["weights"].sum().backward()
    assert sigma.grad.shape == (0,)


def test_gradcheck_float64():
    sigma, rgb, t0, t1, rays, n = pack(3, n_rays=5, max_samples=4, dtype=torch.float64)
    sigma = sigma.requires_grad_(True)
    rgb = rgb.requires_grad_(True)
    bg = torch.rand(3, dtype=torch.float64, requires_grad=True)

    def f(sigma, rgb, bg):
        out = composite_warp(sigma, rgb, t0, t1, rays, n, bg)
        return out["rgb"], out["opacity"], out["depth"], out["weights"]
    assert gradcheck(f, (sigma, rgb, bg), eps=1e-6, atol=1e-6)


def test_half_inputs_composite_in_float32():
    sigma, rgb, t0, t1, rays, n = pack(4)
    out = composite_warp(sigma.half(), rgb.half(), t0.half(), t1.half(), rays, n)
    ref = reference(sigma.half(), rgb.half(), t0.half(), t1.half(), rays, n)
    for key in out:
        assert out[key].dtype == torch.float16
        torch.testing.assert_close(out[key], ref[key])


def test_bad_inputs_raise_one_line_input_errors():
    sigma, rgb, t0, t1, rays, n = pack(5)
    bad = [((sigma.clone().fill_(float("nan")), rgb, t0, t1, rays, n), "NaN"),
           ((-sigma - 1, rgb, t0, t1, rays, n), ">= 0"),
           ((sigma, rgb * float("inf"), t0, t1, rays, n), "rgb contains NaN or inf"),
           ((sigma, rgb, t0, t1, rays.flip(0), n), "sorted"),
           ((sigma, rgb, t0, t1, rays, int(rays.max())), r"\[0, n_rays\)"),
           ((sigma, rgb[:-1], t0, t1, rays, n), "rgb: expected shape"),
           ((sigma[:, None], rgb, t0, t1, rays, n), "sigma: expected shape")]
    for args, match in bad:
        with pytest.raises(InputError, match=match):
            composite_warp(*args)
    with pytest.raises(InputError, match="background"):
        composite_warp(sigma, rgb, t0, t1, rays, n, torch.zeros(2))
    with pytest.raises(InputError, match="t_starts/t_ends"):
        composite_warp(sigma, rgb, t0.requires_grad_(True), t1, rays, n)


def test_split_over_cpu_threads_matches_one_thread():
    sigma, rgb, t0, t1, rays, n = pack(6, n_rays=20000, max_samples=12)
    threads = torch.get_num_threads()
    results = []
    try:
        for k in (1, 2):
            torch.set_num_threads(k)
            s = sigma.clone().requires_grad_(True)
            out = composite_warp(s, rgb, t0, t1, rays, n)
            results.append([out["rgb"], out["weights"], *torch.autograd.grad(loss(out), [s])])
    finally:
        torch.set_num_threads(threads)
    for a, b in zip(*results):
        assert torch.equal(a, b)  # one thread per ray either way: the same arithmetic


def test_constants_agree_with_the_reference():
    assert kernel.TAU_MAX == render.TAU_MAX
    assert kernel.DEPTH_EPS == render._DEPTH_EPS
