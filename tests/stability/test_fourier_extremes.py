"""Fourier features at large L: the float32 limit is warned about, and no L or dtype gives NaN."""

import warnings

import pytest
import torch

from framework.core import registry
from framework.core.discovery import load_plugins
from plugins.encoders.fourier import float32_frequency_limit

load_plugins()


def build(L):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return registry.build("encoder", {"name": "fourier", "num_frequencies": L}, in_dim=3)


@pytest.mark.parametrize("L", [float32_frequency_limit(1.0) + 1, 40, 130])
def test_large_L_is_warned(L):
    with pytest.warns(UserWarning, match="float32 limit"):
        registry.build("encoder", {"name": "fourier", "num_frequencies": L}, in_dim=3)


@pytest.mark.parametrize("dtype,L", [(torch.float32, 30), (torch.float32, 130),
                                     (torch.float64, 1100), (torch.float16, 20),
                                     (torch.bfloat16, 130)], ids=str)
def test_never_nan_features_in_range(dtype, L):
    x = (torch.rand(64, 3) * 2 - 1).to(dtype)
    x[:3] = torch.tensor([[-1.0, 1.0, 0.0], [1e-30, -1e-30, 0.5], [0.999, -0.999, 1e-3]])
    y = build(L)(x)
    assert torch.isfinite(y).all() and (y[:, 3:].abs() <= 1).all()


def test_features_above_the_limit_are_exact_for_the_rounded_input():
    """sin(2^k pi x) of a float32 x is exactly computable: the float32 result must match the
    float64 evaluation at the same (rounded) x, also far above the limit."""
    x = torch.rand(256, 3) * 2 - 1
    enc = build(40)
    y32 = enc(x).double()
    y64 = build(40).double()(x.double())
    torch.testing.assert_close(y32, y64, atol=2e-6, rtol=0)


def test_gradients_stay_finite_at_large_L():
    x = (torch.rand(16, 3) * 2 - 1).requires_grad_(True)
    build(60)(x).sum().backward()
    assert torch.isfinite(x.grad).all()
