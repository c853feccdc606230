"""Encoders: shapes, analytic values, gradients against finite differences (float64), limits."""

import math
import warnings

import numpy as np
import pytest
import torch
from torch.autograd import gradcheck

from framework.core import registry
from framework.core.discovery import load_plugins
from framework.core.errors import ConfigError, InputError
from plugins.encoders.fourier import float32_frequency_limit
from plugins.encoders.hash import PRIMES, level_resolutions

load_plugins()


def build(name, in_dim=3, **cfg):
    return registry.build("encoder", {"name": name, **cfg}, in_dim=in_dim)


SMALL_HASH = dict(num_levels=4, features_per_level=2, log2_table_size=10, base_resolution=4,
                  max_resolution=32)
CASES = [("fourier", 3, {"num_frequencies": 4}), ("oneblob", 2, {"bins": 8}),
         ("oneblob", 2, {"bins": 8, "boundary": "wrap"}), ("hash", 3, SMALL_HASH),
         ("sh", 3, {"degree": 4})]


@pytest.mark.parametrize("name,in_dim,cfg", CASES)
def test_shapes_and_empty_input(name, in_dim, cfg):
    enc = build(name, in_dim, **cfg)
    assert enc(torch.rand(7, in_dim)).shape == (7, enc.out_dim)
    assert enc(torch.rand(0, in_dim)).shape == (0, enc.out_dim)


@pytest.mark.parametrize("name,in_dim,cfg", CASES)
def test_bad_input_raises_input_error(name, in_dim, cfg):
    enc = build(name, in_dim, **cfg)
    with pytest.raises(InputError, match="shape"):
        enc(torch.rand(4, in_dim + 1))
    x = torch.rand(4, in_dim)
    x[1, 0] = float("nan")
    with pytest.raises(InputError, match="NaN"):
        enc(x)


TINY_HASH = dict(num_levels=2, features_per_level=2, log2_table_size=6, base_resolution=2,
                 max_resolution=4)  # one dense, one hashed level; 182 parameters


@pytest.mark.parametrize("name,in_dim,cfg", CASES[:3] + [("hash", 3, TINY_HASH)] + CASES[4:])
def test_gradient_matches_finite_differences(name, in_dim, cfg):
    enc = build(name, in_dim, **cfg).double()
    if name == "hash":  # visible features, so the input gradient is not ~1e-4 of nothing
        torch.nn.init.normal_(enc.embeddings)
    x = (torch.rand(4, in_dim, dtype=torch.float64) * 0.9 + 0.05).requires_grad_(True)
    params = [p for p in enc.parameters()]
    assert gradcheck(lambda x, *p: enc(x), (x, *params), eps=1e-6, atol=1e-5)


# --- Fourier -----------------------------------------------------------------------------
def test_fourier_values_and_layout():
    enc = build("fourier", 2, num_frequencies=3, input_scale=0.5)
    x = torch.tensor([[0.3, -0.7]], dtype=torch.float64)
    y = enc(x)[0]
    xs = 0.5 * x[0]
    k = torch.arange(3, dtype=torch.float64)
    sin = torch.sin(2 ** k[None] * math.pi * xs[:, None]).flatten()
    cos = torch.cos(2 ** k[None] * math.pi * xs[:, None]).flatten()
    torch.testing.assert_close(y, torch.cat([xs, sin, cos]), rtol=0, atol=1e-12)
    assert build("fourier", 2, num_frequencies=3, include_input=False).out_dim == 12


def test_fourier_window_opens_coarse_to_fine():
    enc = build("fourier", 1, num_frequencies=4, anneal_steps=100, include_input=False)
    x = torch.rand(5, 1)
    assert torch.count_nonzero(enc(x)) == 0  # step 0: all frequencies off
    enc.set_step(50)  # alpha = 2: k = 0, 1 fully on, k >= 2 off
    np.testing.assert_allclose(enc.window().numpy(), [1, 1, 0, 0], atol=1e-7)
    enc.set_step(62.5)  # alpha = 2.5: k = 2 at (1 - cos(pi / 2)) / 2 = 0.5
    np.testing.assert_allclose(enc.window().numpy(), [1, 1, 0.5, 0], atol=1e-7)
    enc.set_step(10 ** 6)
    np.testing.assert_allclose(enc.window().numpy(), [1, 1, 1, 1])
    # the window is checkpointed state: a restored encoder renders like the trained one
    fresh = build("fourier", 1, num_frequencies=4, anneal_steps=100, include_input=False)
    fresh.load_state_dict(enc.state_dict())
    torch.testing.assert_close(fresh(x), enc(x))


def _feature_correlation(k: int, radius: float) -> float:
    """Correlation of float32 sin(2^k pi x) with the float64 value at the same float32 x."""
    x32 = torch.rand(20000, generator=torch.Generator().manual_seed(k)) * radius / 2 + radius / 2
    f32 = torch.sin(x32 * 2.0 ** k * math.pi).double()
    f64 = torch.sin(x32.double() * 2.0 ** k * math.pi)
    return float(torch.corrcoef(torch.stack([f32, f64]))[0, 1])


@pytest.mark.parametrize("radius", [1.0, 8.0])
def test_fourier_float32_limit_is_where_information_is_lost(radius):
    limit = float32_frequency_limit(radius)
    assert 2 ** (limit - 1) * math.pi * radius < 2 ** 24 <= 2 ** limit * math.pi * radius
    assert _feature_correlation(limit - 3, radius) > 0.99
    assert abs(_feature_correlation(limit + 3, radius)) < 0.3


def test_fourier_warns_above_the_float32_limit():
    limit = float32_frequency_limit(2.0)
    with pytest.warns(UserWarning, match="float32 limit"):
        build("fourier", 3, num_frequencies=limit + 1, input_scale=2.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        build("fourier", 3, num_frequencies=limit, input_scale=2.0)


def test_fourier_config_errors_name_the_field():
    with pytest.raises(ConfigError, match="num_frequencies"):
        build("fourier", num_frequencies=-1)
    with pytest.raises(ConfigError, match="input_scale"):
        build("fourier", input_scale=0.0)


# --- one-blob ----------------------------------------------------------------------------
@pytest.mark.parametrize("boundary", ["clamp", "wrap"])
def test_oneblob_is_a_distribution_also_at_the_range_ends(boundary):
    enc = build("oneblob", 1, bins=8, low=-2.0, high=3.0, boundary=boundary)
    x = torch.tensor([[-2.0], [3.0], [0.5], [-1.999], [2.999]], dtype=torch.float64)
    y = enc(x)
    assert (y >= 0).all()
    torch.testing.assert_close(y.sum(dim=1), torch.ones(5, dtype=torch.float64), atol=1e-14,
                               rtol=0)
    if boundary == "wrap":
        torch.testing.assert_close(y[0], y[1], atol=0, rtol=0)  # low and high are one point
    else:  # mirror symmetry of the range ends, and the end bins hold more than half
        torch.testing.assert_close(y[0], y[1].flip(0), atol=1e-15, rtol=0)
        assert y[0, 0] > 0.5


def test_oneblob_matches_gaussian_bin_masses():
    enc = build("oneblob", 1, bins=4, sigma=0.1)
    y = enc(torch.tensor([[0.4]], dtype=torch.float64))[0]
    cdf = lambda e: 0.5 * (1 + math.erf((e - 0.4) / (0.1 * math.sqrt(2))))  # noqa: E731
    edges = [-math.inf, 0.25, 0.5, 0.75, math.inf]
    expected = [cdf(b) - cdf(a) for a, b in zip(edges[:-1], edges[1:])]
    np.testing.assert_allclose(y.numpy(), expected, atol=1e-15)
    assert int(y.argmax()) == 1  # 0.4 lies in bin [0.25, 0.5)


def test_oneblob_clamps_outside_and_wraps_periodically():
    clamp = build("oneblob", 1, bins=6)
    torch.testing.assert_close(clamp(torch.tensor([[-5.0]])), clamp(torch.tensor([[0.0]])))
    wrap = build("oneblob", 1, bins=6, boundary="wrap")
    torch.testing.assert_close(wrap(torch.tensor([[1.3]])), wrap(torch.tensor([[0.3]])),
                               atol=1e-6, rtol=0)
    assert wrap.out_dim == 6 and build("oneblob", 4, bins=6).out_dim == 24


# --- hash --------------------------------------------------------------------------------
def test_hash_levels_grow_geometrically_to_the_finest():
    assert level_resolutions(16, 16, 2048)[0] == 16 and level_resolutions(16, 16, 2048)[-1] == 2048
    res = np.array(level_resolutions(8, 4, 512), dtype=float)
    growth = math.exp(math.log(512 / 4) / 7)
    np.testing.assert_allclose(res, np.floor(4 * growth ** np.arange(8) * (1 + 1e-12)))
    assert level_resolutions(1, 16, 16) == [16]


def test_hash_dense_levels_are_collision_free_and_hashed_ones_use_the_primes():
    enc = build("hash", **SMALL_HASH)  # resolutions 4, 8, 16, 32; T = 1024: 5^3, 9^3 fit
    assert enc.resolutions == [4, 8, 16, 32] and enc.num_dense == 2
    n = enc.resolutions[0]
    g = torch.stack(torch.meshgrid(*[torch.arange(n + 1)] * 3, indexing="ij"), -1).reshape(-1, 3)
    rows, _ = enc.level_indices(g.double() / n)
    level0 = rows[:, 0].unique()
    assert len(level0) == (n + 1) ** 3 and level0.max() < (n + 1) ** 3  # a bijection
    # a hashed level: the reference's uint32 arithmetic, corner (1, 0, 0) of the cell of x
    x = torch.tensor([[0.30, 0.55, 0.81]], dtype=torch.float64)
    rows, _ = enc.level_indices(x)
    i, j, k = (int(math.floor(v * 32)) for v in x[0].tolist())
    h = ((i + 1) * PRIMES[0] ^ j * PRIMES[1] ^ k * PRIMES[2]) & 0xFFFFFFFF
    assert int(rows[0, 3, 1]) == int(enc._offsets[3]) + h % 1024


def test_hash_reproduces_linear_functions_and_vertex_values():
    enc = build("hash", num_levels=1, features_per_level=1, log2_table_size=12,
                base_resolution=8, max_resolution=8).double()
    n, slope = 8, torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64)
    g = torch.stack(torch.meshgrid(*[torch.arange(n + 1)] * 3, indexing="ij"), -1).reshape(-1, 3)
    with torch.no_grad():  # dense level: vertex (i, j, k) at row i + 9 j + 81 k
        rows = g[:, 0] + (n + 1) * g[:, 1] + (n + 1) ** 2 * g[:, 2]
        enc.embeddings[rows, 0] = (g.double() / n) @ slope + 0.25
    x = torch.rand(50, 3, dtype=torch.float64)
    expected = x @ slope + 0.25
    torch.testing.assert_close(enc(x)[:, 0], expected, atol=1e-12, rtol=0)
    corner = torch.tensor([[1.0, 1.0, 1.0]], dtype=torch.float64)  # the far corner is valid
    torch.testing.assert_close(enc(corner)[0, 0], torch.tensor(-0.25, dtype=torch.float64))


def test_hash_init_range_outside_points_and_chunking():
    enc = build("hash", **SMALL_HASH, chunk_size=7)
    assert enc.embeddings.abs().max() <= 1e-4 and enc.out_dim == 8
    torch.nn.init.normal_(enc.embeddings)
    x = torch.rand(30, 3)
    whole = build("hash", **SMALL_HASH)
    whole.load_state_dict(enc.state_dict())
    torch.testing.assert_close(enc(x), whole(x))  # chunks of 7 points == one call
    outside = torch.tensor([[1.5, 0.5, -0.2]])
    torch.testing.assert_close(enc(outside), enc(outside.clamp(0, 1)))
    masked = build("hash", **SMALL_HASH, outside="zero")
    masked.load_state_dict(enc.state_dict())
    assert torch.count_nonzero(masked(outside)) == 0
    torch.testing.assert_close(masked(x), enc(x))


@pytest.mark.slow
def test_hash_compiled_kernel_matches_eager():
    eager = build("hash", **SMALL_HASH)
    torch.nn.init.normal_(eager.embeddings)
    compiled = build("hash", **SMALL_HASH, compile=True)
    compiled.load_state_dict(eager.state_dict())
    x = torch.rand(100, 3, requires_grad=True)
    torch.testing.assert_close(compiled(x), eager(x))
    g_eager = torch.autograd.grad(eager(x).square().sum(), [x, eager.embeddings])
    g_compiled = torch.autograd.grad(compiled(x).square().sum(), [x, compiled.embeddings])
    for a, b in zip(g_compiled, g_eager):
        torch.testing.assert_close(a, b)


def test_hash_config_errors():
    with pytest.raises(ConfigError, match="max_resolution"):
        build("hash", base_resolution=64, max_resolution=32)
    with pytest.raises(ConfigError, match="in_dim"):
        build("hash", in_dim=2)
    with pytest.raises(ConfigError, match="outside"):
        build("hash", outside="wrap")


# --- spherical harmonics -----------------------------------------------------------------
def test_sh_is_orthonormal_on_the_sphere():
    """Gauss-Legendre in cos(theta) x uniform phi integrates these polynomials exactly."""
    nodes, weights = np.polynomial.legendre.leggauss(12)
    phi = np.arange(24) * 2 * np.pi / 24
    ct, ph = np.meshgrid(nodes, phi, indexing="ij")
    w = np.repeat(weights[:, None], 24, axis=1) * (2 * np.pi / 24)
    st = np.sqrt(1 - ct ** 2)
    d = torch.tensor(np.stack([st * np.cos(ph), st * np.sin(ph), ct], -1).reshape(-1, 3))
    y = build("sh", degree=4)(d)
    gram = y.T @ (y * torch.tensor(w.reshape(-1, 1)))
    torch.testing.assert_close(gram, torch.eye(16, dtype=torch.float64), atol=1e-12, rtol=0)


def test_sh_normalises_directions():
    enc = build("sh", degree=3)
    d = torch.nn.functional.normalize(torch.randn(5, 3), dim=1)
    torch.testing.assert_close(enc(d * 3.7), enc(d))
    assert enc.out_dim == 9
    with pytest.raises(ConfigError, match="degree"):
        build("sh", degree=5)
