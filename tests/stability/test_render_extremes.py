"""Volume rendering at the extremes: every (sigma, delta) pair of the issue, in float32 and in
half precision, gives finite pixels and gradients and weights in [0, 1]."""

import itertools

import pytest
import torch

from framework.core.contracts import Samples
from framework.rendering.compositing import composite

SIGMAS = (0.0, 1e-8, 1e6, 1e30)
DELTAS = (0.0, 1e-12, 1e3)
DTYPES = (torch.float32, torch.float16, torch.bfloat16)


def _samples(delta: float, m: int, dtype) -> Samples:
    """Two rays of ``m`` contiguous intervals of length ``delta`` starting at t = 1."""
    edges = 1.0 + delta * torch.arange(m + 1, dtype=torch.float64)
    starts, ends = edges[:-1].to(dtype), edges[1:].to(dtype)
    return Samples(torch.zeros(2 * m, 3, dtype=dtype), torch.cat([starts, starts]),
                   torch.cat([ends, ends]), torch.arange(2).repeat_interleave(m), 2)


@pytest.mark.parametrize("dtype", DTYPES, ids=str)
@pytest.mark.parametrize("sigma_value,delta", list(itertools.product(SIGMAS, DELTAS)))
def test_finite_pixels_and_gradients_weights_in_unit_interval(sigma_value, delta, dtype):
    m = 4
    samples = _samples(delta, m, dtype)
    # the second ray mixes the extreme with ordinary values around it
    sigma = torch.cat([torch.full((m,), sigma_value), torch.tensor([1.0, sigma_value, 0.5, 2.0])])
    sigma = sigma.to(dtype).requires_grad_(True)
    rgb = torch.rand(2 * m, 3).to(dtype).requires_grad_(True)
    out = composite(sigma, rgb, samples, torch.tensor([0.2, 0.4, 0.6], dtype=dtype))
    for key, value in out.items():
        assert torch.isfinite(value).all(), key
    w = out["weights"].float()
    assert (w >= 0).all() and (w <= 1).all()
    assert (out["opacity"].float() <= 1 + 1e-2).all()  # half precision rounds
    loss = out["rgb"].sum() + out["opacity"].sum()
    if dtype == torch.float32:  # d depth / d sigma ~ delta * t reaches 1e6: beyond float16
        loss = loss + out["depth"].sum()
    loss.backward()
    assert torch.isfinite(sigma.grad).all() and torch.isfinite(rgb.grad).all()


@pytest.mark.parametrize("delta", [d for d in DELTAS if d > 0])  # delta 0 is transparent
def test_opaque_first_sample_takes_the_whole_weight(delta):
    samples = _samples(delta, 3, torch.float64)  # 1 + 1e-12 is 1 in float32
    sigma = torch.tensor([1e30, 1.0, 1.0] * 2, dtype=torch.float64)
    out = composite(sigma, torch.rand(6, 3, dtype=torch.float64), samples, 0.0)
    torch.testing.assert_close(out["opacity"], torch.ones(2, dtype=torch.float64))
    assert out["weights"][1:3].abs().max() < 1e-30  # exp(-TAU_MAX) behind an opaque sample
