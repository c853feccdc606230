"""Warp hash encoding (framework/kernels/hash_encoding.py) against HashEncoder's torch path:
same layout, values and gradients (table and input points), on grid vertices and faces, at the
domain's boundary, for N = 0, and through torch.autograd.gradcheck in float64."""

import pytest
import torch
from torch.autograd import gradcheck

from framework.core import registry
from framework.core.discovery import load_plugins
from framework.core.errors import ConfigError
from framework.kernels.hash_encoding import hash_encode

load_plugins()

#: resolutions 4, 8, 16, 32 with T = 2^10: two dense levels, two hashed ones
SMALL = dict(num_levels=4, features_per_level=2, log2_table_size=10, base_resolution=4,
             max_resolution=32)
DEFAULT = {}  # the main job's encoder: 8 levels x 2 features, 2^16, 16..512


def pair(dtype=torch.float32, **cfg):
    """A warp encoder and a torch one sharing the same (visible, N(0, 1)) table."""
    torch.manual_seed(0)
    ref = registry.build("encoder", {"name": "hash", **cfg, "kernels": "torch"}, in_dim=3)
    torch.nn.init.normal_(ref.embeddings)
    ref = ref.to(dtype)
    fast = registry.build("encoder", {"name": "hash", **cfg, "kernels": "warp"}, in_dim=3)
    fast = fast.to(dtype)
    fast.load_state_dict(ref.state_dict())
    return fast, ref


def compare(fast, ref, x, atol=1e-5):
    """Forward, table gradient and input gradient of both encoders at ``x``."""
    g = torch.randn(x.shape[0], ref.out_dim, generator=torch.Generator().manual_seed(1),
                    dtype=x.dtype)
    outs, grads = [], []
    for enc in (fast, ref):
        xi = x.clone().requires_grad_(True)
        y = enc(xi)
        outs.append(y)
        grads.append(torch.autograd.grad(y, [xi, enc.embeddings], g))
    torch.testing.assert_close(outs[0], outs[1], atol=atol, rtol=0)
    torch.testing.assert_close(grads[0][1], grads[1][1], atol=atol, rtol=0)  # table
    # the input gradient scales with the finest resolution (d frac / dx = N_l): relative
    scale = grads[1][0].abs().max().clamp(min=1.0)
    torch.testing.assert_close(grads[0][0] / scale, grads[1][0] / scale, atol=atol, rtol=0)


@pytest.mark.parametrize("cfg", [SMALL, DEFAULT], ids=["small", "default"])
def test_matches_the_torch_encoder_on_random_points(cfg):
    fast, ref = pair(**cfg)
    compare(fast, ref, torch.rand(20000, 3, generator=torch.Generator().manual_seed(2)))


def test_vertices_faces_and_the_domain_boundary():
    fast, ref = pair(**SMALL)
    vertices = []
    for n in fast.resolutions:  # every level's lattice planes, the faces 0 and 1 included
        v = torch.arange(n + 1, dtype=torch.float32) / n
        vertices.append(torch.cartesian_prod(v, v[:3], v[-3:]))
    x = torch.cat(vertices)
    faces = torch.rand(300, 3, generator=torch.Generator().manual_seed(3))
    faces[:100, 0], faces[100:200, 1], faces[200:, 2] = 0.0, 1.0, 1.0
    compare(fast, ref, torch.cat([x, faces, torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]])]))


def test_outside_points_clamp_or_zero_like_the_torch_path():
    for outside in ("clamp", "zero"):
        fast, ref = pair(**SMALL, outside=outside)
        x = torch.tensor([[1.5, 0.5, -0.2], [-1e-3, 1.0 + 1e-3, 0.3], [0.2, 0.4, 0.6]])
        compare(fast, ref, x)


def test_gradient_into_the_table_only_or_the_points_only():
    fast, ref = pair(**SMALL)
    x = torch.rand(5000, 3, generator=torch.Generator().manual_seed(5))
    g = torch.randn(5000, ref.out_dim, generator=torch.Generator().manual_seed(6))
    (table,) = torch.autograd.grad(fast(x), [fast.embeddings], g)  # x needs none
    torch.testing.assert_close(table, torch.autograd.grad(ref(x), [ref.embeddings], g)[0],
                               atol=1e-5, rtol=0)
    fast.embeddings.requires_grad_(False)
    ref.embeddings.requires_grad_(False)
    xg = x.clone().requires_grad_(True)
    (gx,) = torch.autograd.grad(fast(xg), [xg], g)  # a frozen table
    (want,) = torch.autograd.grad(ref(xg), [xg], g)
    torch.testing.assert_close(gx / want.abs().max(), want / want.abs().max(), atol=1e-5, rtol=0)


def test_empty_input():
    fast, _ = pair(**SMALL)
    x = torch.zeros(0, 3, requires_grad=True)
    y = fast(x)
    assert y.shape == (0, fast.out_dim)
    gx, gt = torch.autograd.grad(y.sum(), [x, fast.embeddings], allow_unused=True)
    assert gx.shape == (0, 3) and (gt is None or torch.count_nonzero(gt) == 0)


def test_gradcheck_float64():
    fast, _ = pair(torch.float64, num_levels=2, features_per_level=2, log2_table_size=6,
                   base_resolution=2, max_resolution=4)  # one dense level, one hashed
    assert fast.num_dense == 1
    x = (torch.rand(6, 3, dtype=torch.float64) * 0.9 + 0.05).requires_grad_(True)
    table = fast.embeddings.detach().clone().requires_grad_(True)

    def encode(x, table):
        return hash_encode(x, table, fast._res, fast._offsets, fast.num_dense, 6)
    assert gradcheck(encode, (x, table), eps=1e-6, atol=1e-6)


def test_split_over_cpu_threads_matches_one_thread():
    fast, _ = pair(**DEFAULT)
    x = torch.rand(30000, 3, generator=torch.Generator().manual_seed(4), requires_grad=True)
    threads = torch.get_num_threads()
    results = []
    try:
        for n in (1, 2):
            torch.set_num_threads(n)
            y = fast(x)
            results.append((y, *torch.autograd.grad(y.square().sum(), [x, fast.embeddings])))
    finally:
        torch.set_num_threads(threads)
    (y1, gx1, gt1), (y2, gx2, gt2) = results
    assert torch.equal(y1, y2)  # disjoint rows per thread: the same arithmetic
    assert torch.equal(gt1, gt2)  # each level's rows are summed by one worker, in point order
    scale = gx1.abs().max()  # partial input gradients, summed in another order
    torch.testing.assert_close(gx1 / scale, gx2 / scale, atol=1e-6, rtol=0)


def test_bad_kernels_option_and_dtype():
    with pytest.raises(ConfigError, match="encoder.kernels='cuda': must be one of torch, warp"):
        registry.build("encoder", {"name": "hash", "kernels": "cuda"}, in_dim=3)
    fast, _ = pair(**SMALL)
    with pytest.raises(ConfigError, match="float32/float64"):
        fast.half()(torch.rand(4, 3).half())
