"""The one view renderer (framework/rendering/renderer.py): culling, the previous frame's mask,
scaled renders, the per-frame warp grid, and the frame context."""

from __future__ import annotations

import math

import pytest
import torch

from framework.core.config import InferenceConfig
from framework.core.errors import InputError
from tests.test_bake import _view, render, tiny  # noqa: F401  (the module-scoped fixture)


def test_projected_bounds_culling_gives_the_identical_image(tiny):
    """Rays outside the projected occupied box composite to the background anyway."""
    from framework.rendering.avatar import load_avatar
    from framework.rendering.culling import projected_bounds

    checkpoint, baked_path, _ = tiny
    for path in (checkpoint, baked_path):
        avatar = load_avatar(path)
        K, c2h, code = _view(avatar, 40)
        full = render(avatar, K, c2h, 40, code, cull=False, warp_grid=False)
        culled = render(avatar, K, c2h, 40, code, cull=True, warp_grid=False)
        for key in ("rgb", "opacity", "samples_per_ray"):
            torch.testing.assert_close(culled[key], full[key], atol=1e-6, rtol=1e-5)
    x0, y0, x1, y1 = projected_bounds(K, c2h, avatar.graph.sampler.occupied_box(), 40, 40)
    assert 0 <= x0 < x1 <= 40 and 0 <= y0 < y1 <= 40 and (x1 - x0) * (y1 - y0) < 40 * 40


def test_projected_bounds_extremes():
    from framework.rendering.culling import projected_bounds

    K = torch.tensor([[50.0, 0, 50], [0, 50.0, 50], [0, 0, 1]])
    box = torch.tensor([-0.1, -0.1, -0.1, 0.1, 0.1, 0.1])
    eye = torch.eye(4)
    eye[2, 3] = -1.0  # camera at z = -1 looking along +z at the box
    x0, y0, x1, y1 = projected_bounds(K, eye, box, 100, 100)
    # the near face at depth 0.9 spans 50 +- 50 * 0.1 / 0.9 pixels
    assert (x0, y0) == (math.floor(50 - 5 / 0.9), math.floor(50 - 5 / 0.9))
    assert (x1, y1) == (math.floor(50 + 5 / 0.9) + 1,) * 2
    inside = torch.eye(4)  # camera inside the box: a corner is behind it, whole image
    assert projected_bounds(K, inside, box, 100, 100) == (0, 0, 100, 100)
    away = eye.clone()
    away[0, 3] = 10.0  # the box far off to the side: off-screen
    assert projected_bounds(K, away, box, 100, 100) is None


def test_dilated_mask_and_scaled_render(tiny):
    from framework.rendering.avatar import load_avatar
    from framework.rendering.culling import dilated_mask

    opacity = torch.zeros(9, 9)
    opacity[4, 4] = 0.5
    mask = dilated_mask(opacity, 2)
    assert mask.sum().item() == 25 and mask[2:7, 2:7].all()
    with pytest.raises(InputError, match="radius"):
        dilated_mask(opacity, -1)
    avatar = load_avatar(tiny[1])
    K, c2h, code = _view(avatar, 32)
    half = render(avatar, K, c2h, 32, code, scale=2)
    full = render(avatar, K, c2h, 32, code)
    assert half["rgb"].shape == (32, 32, 3)
    assert half["samples_per_ray"].sum().item() < full["samples_per_ray"].sum().item()
    renderer = avatar.renderer(InferenceConfig())
    frame = renderer.prepare(code)
    empty = renderer.render_view(K, c2h, 32, 32, frame, mask=torch.zeros(32, 32, dtype=torch.bool))
    torch.testing.assert_close(empty["rgb"], avatar.background.expand(32, 32, 3))
    with pytest.raises(InputError, match="mask"):
        renderer.render_view(K, c2h, 32, 32, frame, mask=torch.ones(8, 8, dtype=torch.bool))


def test_frame_warp_grid_matches_the_deformer(tiny):
    """Exact at the lattice vertices, close (well under a cell) inside the occupied cells."""
    from framework.rendering.avatar import load_avatar
    from framework.geometry.warp_lattice import WarpLattice

    avatar = load_avatar(tiny[0])
    graph = avatar.graph
    code = avatar.normalise(torch.zeros(graph.code_dim))
    occupancy = graph.sampler.occupancy_grid()
    lattice = WarpLattice.of(occupancy)
    frame = graph.prepare(code, lattice)
    assert frame.warp is not None and frame.deformer_state is not None
    with torch.no_grad():
        exact, _ = graph.deformer(lattice.points, code.expand(len(lattice.points), -1))
        torch.testing.assert_close(frame.warp.apply(lattice.points), exact, atol=1e-5, rtol=0)
        cells = torch.nonzero(occupancy.occupied).squeeze(1)[:200]
        x = graph.sampler.cell_points(cells, jitter=True)
        cell = float((graph.aabb[3:] - graph.aabb[:3]).min()) / occupancy.res
        error = (frame.warp.apply(x) - graph.deformer(x, code.expand(len(x), -1))[0]).norm(
            dim=1).max().item()
        assert error < 0.1 * cell


def test_frame_context_is_immutable_and_per_frame(tiny):
    """Two frames' contexts do not share state: rendering with one after preparing another
    gives that frame's image (no hidden per-frame state on the modules)."""
    import dataclasses

    from framework.rendering.avatar import load_avatar

    avatar = load_avatar(tiny[0])
    renderer = avatar.renderer(InferenceConfig())
    K, c2h, code = _view(avatar, 24)
    other = code + 2.0
    first = renderer.prepare(code)
    alone = renderer.render_view(K, c2h, 24, 24, first)["rgb"]
    renderer.prepare(other)
    torch.testing.assert_close(renderer.render_view(K, c2h, 24, 24, first)["rgb"], alone)
    with pytest.raises(dataclasses.FrozenInstanceError):
        first.code = other
    with pytest.raises(Exception, match="frame code"):
        renderer.prepare(torch.zeros(avatar.graph.code_dim + 1))


@pytest.mark.parametrize("warp_grid", [False, True])
def test_fused_kernels_render_the_torch_image(tiny, warp_grid):
    """kernels=warp (the fused marcher for the bake; the march in rounds for the trained field)
    gives the torch path's image: the same samples, weights and shading."""
    from framework.rendering.avatar import load_avatar

    for path, fused in ((tiny[1], warp_grid), (tiny[0], False)):  # dq_grid: needs the grid
        avatar = load_avatar(path)
        K, c2h, code = _view(avatar, 32)
        renderer = avatar.renderer(InferenceConfig(kernels="warp", warp_grid=warp_grid))
        assert renderer.active["fused_march"] is fused
        assert renderer.active["march_rounds"] is (path == tiny[0])  # the trained nerf
        warp = renderer.render_view(K, c2h, 32, 32, renderer.prepare(code))
        ref = render(avatar, K, c2h, 32, code, kernels="torch", warp_grid=warp_grid)
        assert ref["opacity"].max() > 0.05  # something to compare
        for key in ("rgb", "opacity"):
            torch.testing.assert_close(warp[key], ref[key], atol=2e-5, rtol=0, msg=key)
        seen = ref["opacity"] > 1e-3
        torch.testing.assert_close(warp["depth"][seen], ref["depth"][seen], atol=1e-4, rtol=0)
        torch.testing.assert_close(warp["samples_per_ray"], ref["samples_per_ray"])


def test_inference_options_are_range_checked():
    """The one inference section replaces render.chunk / evaluate.chunk: 0 and absurd values
    fail with one line naming the key."""
    from framework.core.errors import ConfigError

    for bad in ({"chunk": 0}, {"chunk": 1 << 30}, {"scale": 0}, {"mask_radius": -1},
                {"kernels": "cuda"}, {"backend": "tensorrt"}):
        with pytest.raises(ConfigError, match=f"inference.{next(iter(bad))}"):
            InferenceConfig(**bad)


@pytest.mark.parametrize("which", [0, 1], ids=["nerf", "baked"])
@pytest.mark.parametrize("scale", [1, 2])
def test_views_of_one_frame_rendered_together_equal_each_alone(tiny, which, scale):
    """``render_views`` marches all seats' rays in one pass (the fused path: one launch); each
    view equals its own ``render_view``, with a mask on one of them and a view of no rays."""
    from framework.rendering.avatar import load_avatar
    from framework.rendering.renderer import ViewRequest

    avatar = load_avatar(tiny[which])
    renderer = avatar.renderer(InferenceConfig(scale=scale))
    K, c2h, code = _view(avatar, 24)
    frame = renderer.prepare(code)
    other = c2h.clone()
    other[0, 3] += 0.05
    mask = torch.zeros(24, 24, dtype=torch.bool)
    mask[4:20, 6:18] = True
    away = c2h.clone()
    away[0, 3] += 50.0  # the head far off-screen: culled to no rays at all
    views = [ViewRequest(K, c2h, 24, 24), ViewRequest(K, other, 24, 24, mask),
             ViewRequest(K, away, 24, 24), ViewRequest(K, c2h, 16, 24)]
    together = renderer.render_views(views, frame)
    for view, out in zip(views, together):
        alone = renderer.render_view(view.K, view.camera_to_head, view.height, view.width,
                                     frame, view.mask)
        for key in ("rgb", "opacity", "depth", "samples_per_ray"):
            torch.testing.assert_close(out[key], alone[key], atol=1e-5, rtol=1e-5)
    assert together[0]["opacity"].max() > 0.1 and together[2]["opacity"].max() == 0


def test_the_renderer_names_its_path_and_why_faster_ones_were_skipped(tiny):
    """kernels=torch: neither march runs, each skipped for that reason; a baked avatar with the
    Warp kernels takes the fused marcher and skips nothing."""
    from framework.core.config import InferenceConfig
    from framework.rendering.avatar import load_avatar

    trained = load_avatar(tiny[0]).renderer(InferenceConfig(kernels="torch"))
    assert trained.path == "torch_chunks"
    assert set(trained.skipped) == {"fused_march", "march_rounds"}
    assert all("inference.kernels=torch" in why for why in trained.skipped.values())
    assert "render path torch_chunks (not fused_march: " in trained.path_report()
    baked = load_avatar(tiny[1]).renderer(InferenceConfig(kernels="warp"))
    assert (baked.path, baked.skipped) == ("fused_march", {})
    nerf = load_avatar(tiny[0]).renderer(InferenceConfig(kernels="warp"))
    assert nerf.path == "march_rounds"
    assert "not a baked, deferred field" in nerf.skipped["fused_march"]
