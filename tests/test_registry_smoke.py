"""Every registered component of every kind: composed from its YAML, built, run on tiny input.

Parametrised over the registry, so a new plugin is tested without anyone writing a new test.
"""

import pytest
import torch

from framework.core import registry
from framework.core.contracts import Rays
from framework.core.discovery import load_plugins
from tests.conftest import compose

load_plugins()

AABB = torch.tensor([-1.0, -1.0, -1.0, 1.0, 1.0, 1.0])
CODE_DIM = 4


def _component_cfg(kind: str, name: str):
    """The option's YAML composed through conf/config.yaml, as a user would select it."""
    cfg = compose([f"{kind}={name}"])
    assert cfg[kind].name == name
    return cfg[kind]


def _rays(n: int = 6) -> Rays:
    origins = torch.tensor([[0.0, 0.0, -3.0]]).repeat(n, 1)
    directions = torch.nn.functional.normalize(
        torch.cat([torch.rand(n, 2) * 0.4 - 0.2, torch.ones(n, 1)], dim=1), dim=1)
    return Rays(origins, directions, torch.full((n,), 0.5), torch.full((n,), 6.0))


def _params(kind):
    return [pytest.param(name, id=f"{kind}-{name}") for name in registry.names(kind)]


@pytest.mark.parametrize("name", _params("encoder"))
def test_encoder(name):
    enc = registry.build("encoder", _component_cfg("encoder", name), in_dim=3)
    x = torch.rand(5, 3)
    y = enc(x)
    assert y.shape == (5, enc.out_dim) and torch.isfinite(y).all()
    assert enc(x[:0]).shape == (0, enc.out_dim)


@pytest.mark.parametrize("name", _params("field"))
def test_field(name):
    from framework.core.contracts import SplatEvidence, SplatField

    uses_encoder = registry.get("field", name).cls.uses_encoder
    pos = registry.build("encoder", compose([]).encoder, in_dim=3) if uses_encoder else None
    field = registry.build("field", _component_cfg("field", name), pos_encoder=pos, aabb=AABB,
                           code_dim=CODE_DIM)
    if isinstance(field, SplatField):  # rasterised: its contract is one frame's splats
        points = torch.rand(50, 3) * 2 - 1
        field.initialise(SplatEvidence(points=points, surface=torch.ones(50, dtype=torch.bool),
                                       color_at=lambda p: torch.full((len(p), 3), 0.5),
                                       cell_size=0.05))
        splats = field.splats(torch.randn(CODE_DIM), None)
        n = len(splats)
        assert n > 0 and splats.rotations.shape == (n, 3, 3) and splats.scales.shape == (n, 3)
        assert ((splats.opacities > 0) & (splats.opacities < 1)).all()
        assert all(torch.isfinite(t).all() for t in (splats.means, splats.scales, splats.sh))
        return
    x, d = torch.rand(7, 3) * 2 - 1, torch.nn.functional.normalize(torch.randn(7, 3), dim=1)
    sigma, rgb = field(x, d, torch.randn(7, CODE_DIM))
    assert sigma.shape == (7,) and rgb.shape == (7, 3)
    assert torch.isfinite(sigma).all() and (sigma >= 0).all()
    assert ((rgb >= 0) & (rgb <= 1)).all()


@pytest.mark.parametrize("name", _params("sampler"))
def test_sampler(name):
    sampler = registry.build("sampler", _component_cfg("sampler", name), aabb=AABB)
    rays = _rays()
    samples = sampler.sample(rays, training=False)
    assert samples.n_rays == len(rays)
    assert samples.positions.shape == (len(samples), 3)
    assert (samples.t_ends >= samples.t_starts).all()
    assert torch.isfinite(samples.positions).all()


@pytest.mark.parametrize("name", _params("deformer"))
def test_deformer(name):
    deformer = registry.build("deformer", _component_cfg("deformer", name), aabb=AABB,
                              code_dim=CODE_DIM)
    x = torch.rand(9, 3) * 2 - 1
    x_canonical, aux = deformer(x, torch.randn(9, CODE_DIM))
    assert x_canonical.shape == x.shape and torch.isfinite(x_canonical).all()
    assert all(torch.isfinite(v).all() for v in aux.values())


@pytest.mark.parametrize("kind", ["pose", "task"])
def test_every_option_composes_from_yaml(kind):
    for name in registry.names(kind):
        resolved = registry.resolve_config(kind, _component_cfg(kind, name))
        assert resolved.name == name
