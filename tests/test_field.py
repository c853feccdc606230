"""The NeRF field: composition from YAML with nested encoder slots, conditioning, activations."""

import math

import pytest
import torch
from torch.autograd import gradcheck

from framework.core import registry
from framework.core.discovery import load_plugins
from framework.core.errors import ConfigError, InputError
from plugins.fields.heads import TRUNC_EXP_MAX, trunc_exp
from tests.conftest import compose

load_plugins()

AABB = torch.tensor([-0.5, -1.0, 0.0, 0.5, 1.0, 3.0])
C = 4


def small(**cfg):
    base = {"name": "nerf", "hidden_dim": 16, "color_hidden_dim": 16, "geo_feat_dim": 7,
            "dir_encoder": {"name": "sh", "degree": 3}, "code_encoder": {"name": "identity"}}
    return {**base, **cfg}


def make(cfg=None, pos=None, code_dim=C):
    pos = pos or registry.build("encoder", {"name": "fourier", "num_frequencies": 3}, in_dim=3)
    return registry.build("field", cfg or small(), pos_encoder=pos, aabb=AABB, code_dim=code_dim)


def points(n=9, dtype=torch.float32):
    lo, hi = AABB[:3].to(dtype), AABB[3:].to(dtype)
    x = lo + torch.rand(n, 3, dtype=dtype) * (hi - lo)
    return x, torch.nn.functional.normalize(torch.randn(n, 3, dtype=dtype), dim=1)


def test_composes_from_yaml_and_swaps_a_nested_slot():
    cfg = compose(["field=nerf", "encoder=hash", "encoder.log2_table_size=12",
                   "encoder@field.dir_encoder=fourier", "field.dir_encoder.num_frequencies=2"])
    assert cfg.field.dir_encoder.name == "fourier" and cfg.field.code_encoder.name == "identity"
    pos = registry.build("encoder", cfg.encoder, in_dim=3)
    field = registry.build("field", cfg.field, pos_encoder=pos, aabb=AABB, code_dim=C)
    assert field.color_head.dir_encoder.out_dim == 3 * (1 + 2 * 2)
    x, d = points()
    sigma, rgb = field(x, d, torch.randn(9, C))
    assert sigma.shape == (9,) and rgb.shape == (9, 3)
    assert (sigma >= 0).all() and ((rgb > 0) & (rgb < 1)).all()


def test_positions_are_normalised_from_the_aabb_into_the_encoder_domain():
    for name, domain in (("hash", (0.0, 1.0)), ("fourier", (-1.0, 1.0))):
        pos = registry.build("encoder", {"name": name, "log2_table_size": 10} if name == "hash"
                             else {"name": name}, in_dim=3)
        seen = []
        pos.register_forward_hook(lambda m, args, out: seen.append(args[0]))
        field = make(pos=pos)
        field.density(torch.stack([AABB[:3], AABB[3:], (AABB[:3] + AABB[3:]) / 2]),
                      torch.zeros(C))
        expected = torch.tensor([[domain[0]] * 3, [domain[1]] * 3, [sum(domain) / 2] * 3])
        torch.testing.assert_close(seen[0], expected)


def test_code_and_direction_conditioning():
    field = make(small(color_code=True, density_code=False))
    x, d = points()
    c1, c2 = torch.randn(C), torch.randn(C)
    s1, rgb1 = field(x, d, c1)
    s2, rgb2 = field(x, d, c2)
    torch.testing.assert_close(s1, s2)  # density sees only (canonical) position
    assert not torch.allclose(rgb1, rgb2)  # colour sees the expression
    torch.testing.assert_close(field(x, d, c1.expand(9, C))[1], rgb1)  # [C] == [N, C]
    assert not torch.allclose(field(x, -d, c1)[1], rgb1)  # view-dependent
    torch.testing.assert_close(field.density(x, c1), s1)

    blind = make(small(color_code=False, density_code=True, dir_encoder=None))
    s1, rgb1 = blind(x, d, c1)
    s2, rgb2 = blind(x, -d, c2)
    assert blind.color_head.net[0].in_features == 7  # colour sees geometry features only
    torch.testing.assert_close(rgb1, blind(x, -d, c1)[1])  # so it ignores the direction
    assert not torch.allclose(s1, s2)  # density sees the code (NeRFace-style)


def test_oneblob_code_encoder_sets_the_colour_input_width():
    field = make(small(code_encoder={"name": "oneblob", "bins": 5}))
    assert field.color_head.net[0].in_features == 7 + 9 + C * 5


def test_code_errors_name_the_cause():
    field = make()
    x, d = points()
    with pytest.raises(InputError, match="needs an expression code"):
        field(x, d)
    with pytest.raises(InputError, match="code"):
        field(x, d, torch.randn(9, C + 1))
    with pytest.raises(InputError, match="code_dim=0"):
        make(code_dim=0)(x, d, torch.randn(9, C))
    with pytest.raises(InputError, match="dirs"):
        field(x, d[:4], torch.randn(C))
    x[0, 0] = float("nan")
    with pytest.raises(InputError, match="NaN"):
        field(x, d, torch.randn(C))
    sigma, rgb = make(code_dim=0)(*points())  # no expression at all: fine without a code
    assert sigma.shape == (9,)


def test_trunc_exp_clamps_values_and_gradients():
    x = torch.tensor([-3.0, 0.0, 2.0, 100.0, 1e30], requires_grad=True)
    y = trunc_exp(x)
    y.sum().backward()
    expected = torch.exp(torch.tensor([-3.0, 0.0, 2.0, TRUNC_EXP_MAX, TRUNC_EXP_MAX]))
    torch.testing.assert_close(y.detach(), expected)
    torch.testing.assert_close(x.grad, expected)  # finite, and still pushes density down
    xs = (torch.rand(6, dtype=torch.float64) * 20 - 10).requires_grad_(True)
    assert gradcheck(trunc_exp, (xs,), eps=1e-6, atol=1e-6)


def test_field_gradients_match_finite_differences():
    for activation in ("trunc_exp", "softplus"):
        field = make(small(density_activation=activation, hidden_dim=8, color_hidden_dim=8,
                           geo_feat_dim=3)).double()
        x, d = points(4, torch.float64)
        x.requires_grad_(True)
        d.requires_grad_(True)
        code = torch.randn(4, C, dtype=torch.float64, requires_grad=True)
        assert gradcheck(lambda x, d, c: field(x, d, c), (x, d, code), eps=1e-6, atol=1e-5)


def test_softplus_density_is_softplus_of_the_raw_output():
    field = make(small(density_activation="softplus"))
    x, d = points()
    raw = field.density_net(field.pos_encoder(
        (x - AABB[:3]) / (AABB[3:] - AABB[:3]) * 2 - 1))[:, 0]
    torch.testing.assert_close(field.density(x, torch.zeros(C)),
                               torch.nn.functional.softplus(raw))


def test_config_errors():
    with pytest.raises(ConfigError, match="density_activation"):
        make(small(density_activation="relu"))
    with pytest.raises(ConfigError, match="hidden_dim"):
        make(small(hidden_dim=0))
    with pytest.raises(ConfigError, match="position encoder"):
        make(pos=registry.build("encoder", {"name": "identity"}, in_dim=2))
    with pytest.raises(ConfigError, match="aabb"):
        registry.build("field", small(), pos_encoder=registry.build(
            "encoder", {"name": "sh"}, in_dim=3), aabb=torch.ones(6), code_dim=0)
    assert math.isfinite(float(make().density(points()[0], torch.zeros(C)).detach().sum()))
