"""Deformers: identity at initialisation, DQ-grid neighbour semantics, gradients, caching,
regularisers, configs and input errors."""

import math

import pytest
import torch

import plugins.encoders.identity  # noqa: F401  (registers the encoder the deformers default to)
import plugins.deformers.dq_grid  # noqa: F401
import plugins.deformers.none  # noqa: F401
import plugins.deformers.offset  # noqa: F401
from framework.core.errors import ConfigError, InputError
from framework.geometry.dual_quaternion import dq_transform_points
from framework.core.registry import build
from plugins.deformers.common import divergence

AABB = [-1.0, -0.8, -0.6, 1.0, 0.8, 0.6]
C = 4


def make(name, dtype=torch.float32, seed=0, perturb=0.0, **cfg):
    """Build a deformer; ``perturb`` > 0 randomises the zero output layer so it deforms."""
    torch.manual_seed(seed)
    d = build("deformer", {"name": name, **cfg}, aabb=AABB, code_dim=C).to(dtype)
    if perturb:
        with torch.no_grad():
            d.mlp.out.weight.normal_(0.0, perturb)
            d.mlp.out.bias.normal_(0.0, perturb)
    return d


def points(n, dtype=torch.float32, seed=1, margin=0.95):
    g = torch.Generator().manual_seed(seed)
    box = torch.tensor(AABB, dtype=dtype)
    return box[:3] * margin + torch.rand(n, 3, generator=g, dtype=dtype) * (box[3:] - box[:3]) \
        * margin


def codes(n, dtype=torch.float32, seed=2):
    return torch.randn(1, C, generator=torch.Generator().manual_seed(seed), dtype=dtype) \
        .expand(n, C).contiguous()


def test_none_is_the_identity():
    d = build("deformer", "none", aabb=AABB, code_dim=C)
    x = points(50)
    out, aux = d(x, codes(50))
    assert d.rigid and out is x and aux == {}
    assert not list(d.parameters())


@pytest.mark.parametrize("name", ["offset", "dq_grid"])
def test_learned_deformers_are_exact_identities_at_init(name):
    d = make(name)
    x = points(300)
    out, aux = d(x, codes(300))
    assert not d.rigid
    assert torch.equal(out, x)
    assert float(aux["deformer.magnitude"].detach()) == 0.0


@pytest.mark.parametrize("name", ["offset", "dq_grid"])
def test_gradients_reach_the_network(name):
    d = make(name)
    x, c = points(200), codes(200)
    # at init only the zero output layer has a gradient (everything after it is zero)
    out, _ = d(x, c)
    (out * torch.randn_like(out)).sum().backward()
    assert d.mlp.out.weight.grad.abs().sum() > 0
    d.zero_grad()
    d = make(name, perturb=0.05)
    out, _ = d(x, c)
    (out * torch.randn_like(out)).sum().backward()
    for pname, p in d.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, pname


@pytest.mark.parametrize("name", ["offset", "dq_grid"])
def test_frame_state_matches_per_point_code(name):
    """The per-frame path (state once, then the warp per point) is the per-point warp."""
    d = make(name, perturb=0.1)
    x, c = points(100), codes(100)
    expected, _ = d(x, c)
    with torch.no_grad():
        state = d.frame_state(c[0])
        got = d.warp_with_state(x, state)
    assert torch.allclose(got, expected, atol=1e-6)
    state = d.frame_state(c[0])  # with gradients on the state stays differentiable
    assert d.warp_with_state(x, state).requires_grad


@pytest.mark.parametrize("name", ["offset", "dq_grid"])
def test_mixed_codes_in_one_batch(name):
    """A batch mixing frames gives each point its own frame's warp."""
    d = make(name, perturb=0.1)
    x = points(120)
    ca, cb = codes(60, seed=3), codes(60, seed=4)
    mixed, _ = d(x, torch.cat((ca, cb)))
    a, _ = d(x[:60], ca)
    b, _ = d(x[60:], cb)
    assert torch.allclose(mixed, torch.cat((a, b)), atol=1e-6)
    assert not torch.allclose(a, d(x[:60], cb)[0], atol=1e-4)  # the code matters


def test_dq_grid_k1_is_the_nearest_nodes_transform():
    d = make("dq_grid", perturb=0.2, k=1, neighbourhood=3, resolution=6)
    nodes = d.node_positions()
    g = torch.Generator().manual_seed(5)
    # points well inside their nearest node's reach (< 0.3 spacings away)
    pick = torch.randint(len(nodes), (64,), generator=g)
    x = nodes[pick] + (torch.rand(64, 3, generator=g) - 0.5) * 0.3 * d.spacing
    c = codes(64)
    out, _ = d(x, c)
    nearest = torch.cdist(x, nodes).argmin(1)  # brute force, test only
    assert torch.equal(nearest, pick)
    table = d.node_transforms(c[:1])[0]
    assert torch.allclose(out, dq_transform_points(table[nearest], x), atol=1e-5)


def test_dq_grid_nodes_rotate_about_themselves():
    """With only rotation outputs, each node's transform fixes the node's own position, so a
    small rotation is a local change, not a swing about the head's origin."""
    d = make("dq_grid", perturb=0.3)
    with torch.no_grad():
        d.mlp.out.weight[3:].zero_()  # the translation rows
        d.mlp.out.bias[3:].zero_()
    g = d.node_positions()
    table = d.node_transforms(codes(1))[0]
    assert torch.allclose(dq_transform_points(table, g), g, atol=1e-5)
    assert not torch.allclose(dq_transform_points(table, g + 0.1), g + 0.1, atol=1e-3)


def test_dq_grid_far_and_inactive_points_are_unchanged():
    d = make("dq_grid", perturb=0.3)
    far = torch.tensor([[5.0, 5.0, 5.0], [-40.0, 0.0, 0.0], [0.0, 1e30, 0.0]])
    out, _ = d(far, codes(3))
    assert torch.equal(out, far)
    # activate only around one corner of the box: the opposite corner is left alone
    corner = torch.tensor([[-0.9, -0.7, -0.5]])
    d.set_active_nodes(corner)
    assert 0 < d.num_active_nodes < d.active.numel()
    probe = torch.tensor([[-0.9, -0.7, -0.5], [0.9, 0.7, 0.5]])
    out, _ = d(probe, codes(2))
    assert not torch.allclose(out[0], probe[0]) and torch.equal(out[1], probe[1])
    d.set_active_nodes(torch.zeros(d.dims, dtype=torch.bool))
    assert torch.equal(d(probe, codes(2))[0], probe)


def test_dq_grid_activation_keeps_parameters_and_state():
    d = make("dq_grid", perturb=0.1)
    x = points(80)
    full, _ = d(x, codes(80))
    params = {k: v.clone() for k, v in d.named_parameters()}
    d.set_active_nodes(x)  # every node within reach of x (plus a margin) stays active
    assert d.num_active_nodes < d.active.numel()
    assert all(torch.equal(params[k], v) for k, v in d.named_parameters())
    assert torch.allclose(d(x, codes(80))[0], full, atol=1e-6)
    # the active set travels in the state dict; the index table is rebuilt on load
    fresh = make("dq_grid")
    fresh.load_state_dict(d.state_dict())
    assert fresh.num_active_nodes == d.num_active_nodes
    assert torch.allclose(fresh(x, codes(80))[0], full, atol=1e-6)


def test_dq_grid_warp_is_continuous():
    """The shifted weights make the warp continuous across cell faces and neighbour swaps:
    along a fine line through many cells, consecutive outputs differ by O(step)."""
    for k, nb in ((4, 2), (8, 2), (5, 3)):
        d = make("dq_grid", perturb=0.3, k=k, neighbourhood=nb, resolution=5)
        t = torch.linspace(0, 1, 4001)[:, None]
        line = torch.tensor([[-0.9, -0.7, -0.5]]) + t * torch.tensor([[1.7, 1.3, 0.9]])
        with torch.no_grad():
            out, _ = d(line, codes(len(line)))
        jumps = (out[1:] - out[:-1]).norm(dim=1)
        step = (line[1] - line[0]).norm()
        assert float(jumps.max()) < 20 * float(step), (k, nb)


@pytest.mark.parametrize("rotation", ["axis_angle", "quaternion"])
def test_dq_grid_gradcheck_float64(rotation):
    d = make("dq_grid", dtype=torch.float64, perturb=0.3, resolution=3, k=4, width=8,
             rotation=rotation)
    x = points(6, dtype=torch.float64).requires_grad_(True)
    w = d.mlp.out.weight.detach().clone().requires_grad_(True)
    # learned codes come from a per-frame table: identical rows share one network evaluation,
    # and the table row receives the total gradient (one frame, and two frames mixed)
    table = torch.randn(2, C, dtype=torch.float64, requires_grad=True)
    for frames in (torch.zeros(6, dtype=torch.long), torch.tensor([0, 1, 0, 1, 1, 0])):
        def fn(x, table, w):
            return torch.func.functional_call(d, {"mlp.out.weight": w}, (x, table[frames]))[0]

        assert torch.autograd.gradcheck(fn, (x, table, w))


def test_offset_gradcheck_float64():
    d = make("offset", dtype=torch.float64, perturb=0.3, width=8, depth=2)
    x = points(5, dtype=torch.float64).requires_grad_(True)
    c = codes(5, dtype=torch.float64).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x, c: d(x, c)[0], (x, c))


@pytest.mark.parametrize("name", ["offset", "dq_grid"])
def test_divergence_matches_finite_differences(name):
    d = make(name, dtype=torch.float64, perturb=0.3)
    x, c = points(7, dtype=torch.float64), codes(7, dtype=torch.float64)
    div = divergence(d.warp, x, c)
    eps, fd = 1e-6, torch.zeros(7, dtype=torch.float64)
    for i in range(3):
        e = torch.zeros(3, dtype=torch.float64)
        e[i] = eps
        fd += (d.warp(x + e, c)[:, i] - d.warp(x - e, c)[:, i]) / (2 * eps)
    assert torch.allclose(div, fd - 3.0, atol=1e-6)


def test_regularisers_are_weighted_and_differentiable():
    x, c = points(64), codes(64)
    d = make("offset", perturb=0.1, magnitude_weight=2.0, magnitude_norm="l1",
             divergence_weight=0.5, divergence_samples=16)
    out, aux = d(x, c)
    l1 = ((out - x) / d.scale).abs().sum(-1).mean()
    assert torch.allclose(aux["deformer.magnitude"], 2.0 * l1)
    assert aux["deformer.divergence"] > 0
    aux["deformer.divergence"].backward()
    assert d.mlp.out.weight.grad.abs().sum() > 0
    with torch.no_grad():  # no terms when nothing is trained
        assert d(x, c)[1] == {}
    assert make("offset", magnitude_weight=0.0)(x, c)[1] == {}


def test_dtype_and_empty_batches():
    d = make("dq_grid", dtype=torch.float64, perturb=0.1)
    out, _ = d(points(10, dtype=torch.float64), codes(10, dtype=torch.float64))
    assert out.dtype == torch.float64
    for name in ("offset", "dq_grid"):
        empty, aux = make(name)(torch.zeros(0, 3), torch.zeros(0, C))
        assert empty.shape == (0, 3) and aux == {}


def test_code_free_deformers():
    d = build("deformer", "dq_grid", aabb=AABB, code_dim=0)
    x = points(10)
    assert torch.equal(d(x)[0], x)
    assert torch.equal(build("deformer", "offset", aabb=AABB, code_dim=0)(x)[0], x)


@pytest.mark.parametrize("name", ["offset", "dq_grid"])
def test_bad_inputs_raise_input_errors(name):
    d = make(name)
    x, c = points(10), codes(10)
    with pytest.raises(InputError, match=r"points: expected shape \[\*, 3\]"):
        d(torch.zeros(10, 2), c)
    with pytest.raises(InputError, match="points must be floating"):
        d(torch.zeros(10, 3, dtype=torch.long), c)
    with pytest.raises(InputError, match=r"code \(one row per point\): expected shape \[10, 4\]"):
        d(x, c[:5])
    with pytest.raises(InputError, match="NaN"):
        d(torch.full((10, 3), math.nan), c)
    with pytest.raises(InputError, match="NaN"):
        d(x, torch.full((10, C), math.nan))
    with pytest.raises(InputError, match="needs an expression code per point"):
        d(x, None)
    with pytest.raises(InputError, match=r"frame_state: one expression code: expected shape \[4\]"):
        d.frame_state(c)
    with pytest.raises(InputError, match=r"expected shape \[\*, 3\]"):
        build("deformer", "none", aabb=AABB, code_dim=C)(torch.zeros(3))


def test_bad_active_sets_raise_input_errors():
    d = make("dq_grid")
    with pytest.raises(InputError, match="lattice's shape"):
        d.set_active_nodes(torch.ones(2, 2, 2, dtype=torch.bool))
    with pytest.raises(InputError, match="NaN"):
        d.set_active_nodes(torch.tensor([[math.nan, 0.0, 0.0]]))


@pytest.mark.parametrize("name, cfg, field", [
    ("offset", {"width": 0}, "width"),
    ("offset", {"magnitude_norm": "l3"}, "magnitude_norm"),
    ("offset", {"divergence_samples": 0}, "divergence_samples"),
    ("dq_grid", {"k": 9}, "k"),
    ("dq_grid", {"neighbourhood": 4}, "neighbourhood"),
    ("dq_grid", {"radius": 0.0}, "radius"),
    ("dq_grid", {"resolution": 1}, "resolution"),
    ("dq_grid", {"rotation": "euler"}, "rotation"),
    ("dq_grid", {"pos_encoder": {"name": "no_such_encoder"}}, "no_such_encoder"),
])
def test_bad_configs_raise_config_errors(name, cfg, field):
    with pytest.raises(ConfigError, match=field):
        build("deformer", {"name": name, **cfg}, aabb=AABB, code_dim=C)


@pytest.mark.parametrize("aabb", [[0, 0, 0, 1, 1], [0, 0, 0, 1, -1, 1], [0, 0, 0, 1, 1, math.inf]])
def test_bad_boxes_raise_config_errors(aabb):
    with pytest.raises(ConfigError, match="aabb"):
        build("deformer", "dq_grid", aabb=aabb, code_dim=C)


@pytest.mark.parametrize("name", ["none", "offset", "dq_grid"])
def test_yaml_composes_builds_and_starts_at_identity(name):
    from hydra import compose, initialize_config_module

    from framework.core.discovery import load_plugins

    load_plugins()
    with initialize_config_module("conf", version_base="1.3"):
        cfg = compose("config", overrides=[f"deformer={name}"])
        if name != "none":  # nested encoder slots take overrides like any group
            swapped = compose("config", overrides=[f"deformer={name}",
                                                   "encoder@deformer.code_encoder=identity",
                                                   "deformer.code_encoder.scale=2.0"])
            assert swapped.deformer.code_encoder.scale == 2.0
    d = build("deformer", cfg.deformer, aabb=torch.tensor(AABB), code_dim=C)
    x = points(20)
    assert torch.equal(d(x, codes(20))[0], x)


REGION = [0.2, -0.8, -0.6, 1.0, 0.8, 0.6]  # the +x part of the box moves, the rest is still


def test_dq_grid_region_keeps_nodes_within_reach_of_it_only():
    d = make("dq_grid", resolution=8, region=REGION)
    g = d.node_positions()
    reach = float(d.spacing)  # neighbourhood 2: one spacing
    assert 0 < d.num_active_nodes < d.active.numel()
    assert bool((g[:, 0] >= REGION[0] - reach - 1e-6).all())
    d.set_active_nodes(points(400))  # points everywhere: still only the region's nodes
    assert bool((d.node_positions()[:, 0] >= REGION[0] - reach - 1e-6).all())


@pytest.mark.parametrize("mixed_codes", [False, True])
def test_dq_grid_region_blends_only_near_nodes_and_matches_the_full_blend(mixed_codes):
    d = make("dq_grid", dtype=torch.float64, resolution=8, region=REGION, perturb=0.3)
    x = points(300, dtype=torch.float64).requires_grad_(True)
    c = torch.randn(300, C, dtype=torch.float64, generator=torch.Generator().manual_seed(3)) \
        if mixed_codes else codes(300, dtype=torch.float64)
    restricted, _ = d(x, c)
    grad_restricted, = torch.autograd.grad(restricted.square().sum(), x)
    d.cfg.region = None  # same active nodes, blend computed for every point
    full, _ = d(x, c)
    grad_full, = torch.autograd.grad(full.square().sum(), x)
    assert torch.allclose(restricted, full, atol=1e-12)
    assert torch.allclose(grad_restricted, grad_full, atol=1e-10)
    still = x[:, 0] < REGION[0] - 2.5 * float(d.spacing)  # out of every active node's reach
    assert bool(still.any()) and torch.equal(restricted[still], x[still])
    assert not torch.allclose(restricted[~still], x[~still])


def test_dq_grid_region_must_be_a_box():
    for bad in ([0.0, 0.0, 0.0, 1.0, 1.0], [0.0, 0.0, 0.0, -1.0, 1.0, 1.0],
                [0.0, 0.0, 0.0, math.nan, 1.0, 1.0]):
        with pytest.raises(ConfigError, match="deformer.region"):
            make("dq_grid", region=bad)
