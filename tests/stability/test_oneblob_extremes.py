"""One-blob at the range ends, far outside, and with tiny or huge kernels (property tests)."""

import math

import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from framework.core import registry
from framework.core.discovery import load_plugins

load_plugins()


def build(**cfg):
    return registry.build("encoder", {"name": "oneblob", **cfg}, in_dim=1)


@settings(max_examples=60, deadline=None)
@given(u=st.floats(-5.0, 6.0), sigma=st.floats(1e-9, 10.0), bins=st.integers(1, 64),
       boundary=st.sampled_from(["clamp", "wrap"]))
def test_always_a_distribution_with_finite_gradients(u, sigma, bins, boundary):
    if boundary == "wrap" and sigma > 1.0:
        sigma = 1.0  # a wider periodic kernel is uniform anyway (and needs many copies)
    enc = build(bins=bins, sigma=sigma, low=-1.0, high=2.0, boundary=boundary)
    x = torch.tensor([[u]], dtype=torch.float64, requires_grad=True)
    y = enc(x)
    assert torch.isfinite(y).all() and (y >= 0).all()
    assert math.isclose(float(y.detach().sum()), 1.0, abs_tol=1e-9)
    (y * torch.arange(bins, dtype=torch.float64)).sum().backward()
    assert torch.isfinite(x.grad).all()


def test_tiny_kernel_is_a_hard_one_hot_and_splits_on_an_edge():
    enc = build(bins=4, sigma=1e-12)
    y = enc(torch.tensor([[0.1], [0.5], [1.0], [0.0]], dtype=torch.float64))
    torch.testing.assert_close(y[0], torch.tensor([1.0, 0, 0, 0], dtype=torch.float64))
    torch.testing.assert_close(y[1], torch.tensor([0, 0.5, 0.5, 0], dtype=torch.float64))
    torch.testing.assert_close(y[2], torch.tensor([0, 0, 0, 1.0], dtype=torch.float64))
    torch.testing.assert_close(y[3], torch.tensor([1.0, 0, 0, 0], dtype=torch.float64))


def test_float32_range_ends():
    enc = build(bins=16, low=-1e6, high=1e6)
    y = enc(torch.tensor([[-1e6], [1e6], [3e38], [-3e38]]))
    assert torch.isfinite(y).all()
    torch.testing.assert_close(y.sum(1), torch.ones(4))
