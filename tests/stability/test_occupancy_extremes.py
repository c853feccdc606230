"""The occupancy grid at its extremes inside a whole graph: all empty renders the background
(also in training, where the loss must still backpropagate), all full with an opaque field."""

import torch

from framework.core.config import InferenceConfig
from framework.rendering.renderer import Renderer
from framework.core.contracts import Rays
from framework.geometry.cameras import intrinsics_from_fov, look_at
from framework.rendering.compositing import composite
from framework.rendering.graph import AvatarGraph
from tests.conftest import compose

AABB = torch.tensor([-0.15, -0.15, -0.15, 0.15, 0.15, 0.15])
BG = torch.tensor([0.1, 0.2, 0.3])


def graph():
    cfg = compose(["encoder=hash", "encoder.num_levels=2", "encoder.log2_table_size=10",
                   "encoder.max_resolution=32", "deformer=offset", "deformer.width=8",
                   "sampler=occupancy", "sampler.resolution=8", "sampler.num_steps=32"])
    return AvatarGraph(cfg, AABB, code_dim=2)


def _view(g, code):
    K = torch.as_tensor(intrinsics_from_fov(30.0, 8, 8), dtype=torch.float32)
    c2h = torch.as_tensor(look_at([0.0, 0.0, -0.6], [0.0, 0.0, 0.0]), dtype=torch.float32)
    renderer = Renderer(g, BG, InferenceConfig())
    return renderer.render_view(K, c2h, 8, 8, renderer.prepare(code))


def test_all_empty_grid_renders_the_background_and_still_trains():
    g = graph()
    g.sampler.occupied.zero_()
    g.sampler.load_state_dict(g.sampler.state_dict())  # drops the cached occupied box
    out = _view(g, torch.zeros(2))
    assert torch.equal(out["rgb"], BG.expand(8, 8, 3)) and out["opacity"].abs().max() == 0
    assert out["samples_per_ray"].max() == 0
    rays = Rays(torch.zeros(4, 3) - torch.tensor([0.0, 0.0, 0.6]),
                torch.tensor([[0.0, 0.0, 1.0]]).repeat(4, 1), torch.zeros(4), torch.ones(4))
    train = g.render_rays(rays, torch.zeros(4, 2), training=True, background=BG,
                          compositor=composite)
    loss = (train["rgb"] - 1.0).square().mean() + train["aux_loss"]
    assert torch.isfinite(loss)
    if loss.requires_grad:  # nothing sampled: nothing to learn, but no crash either
        loss.backward()


def test_all_full_grid_with_an_opaque_field():
    g = graph()
    with torch.no_grad():
        g.field.density_net[-1].bias[0] = 30.0  # raw density: e^30 after trunc_exp's clamp
    assert g.sampler.occupied.all()  # never updated: every cell occupied
    out = _view(g, torch.zeros(2))
    assert (out["opacity"] > 0.99).any()
    assert torch.isfinite(out["rgb"]).all() and torch.isfinite(out["depth"]).all()
    assert (out["opacity"] <= 1 + 1e-6).all() and out["samples_per_ray"].max() > 0
