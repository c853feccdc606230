"""Gaussian splatting (framework/kernels/splatting*.py, framework/rendering/splatting.py): the
Warp blend against its torch reference (values and gradients), the reference against finite
differences and analytic cases, and the extremes the issue names."""

import math

import pytest
import torch

from framework.core.contracts import Splats
from framework.core.errors import InputError
from framework.kernels import splatting_reference as ref
from framework.rendering.splatting import rasterise, sh_colors, splatter

H, W = 24, 40
K = torch.tensor([[40.0, 0.0, 20.0], [0.0, 40.0, 12.0], [0.0, 0.0, 1.0]])
EYE = torch.eye(4)
BG = torch.tensor([0.1, 0.2, 0.3])


def scene(n, seed=0, spread=0.15, size=0.02, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=g) * spread + torch.tensor([0.0, 0.0, 0.6])
    L = torch.randn(n, 3, 3, generator=g) * size
    cov = L @ L.transpose(1, 2) + 1e-6 * torch.eye(3)
    opacity = torch.rand(n, generator=g) * 0.9 + 0.05
    colors = torch.rand(n, 3, generator=g)
    return [t.to(dtype) for t in (means, cov, opacity, colors)]


def blend(kind, means, cov, opacity, colors, height=H, width=W, K=K, cam=EYE, bg=BG):
    projected = ref.project(means, cov, K.to(means), cam.to(means), height, width)
    bins = ref.bin_bands(projected, height, width)
    return splatter(kind).blend(projected, opacity, colors, bg.to(means), bins)


def loss_of(out):
    n = len(out["T"])
    weights = torch.linspace(0.1, 1.0, 3 * n, dtype=out["rgb"].dtype).reshape(n, 3)
    return (out["rgb"] * weights).sum() + (out["T"] ** 2).sum() + out["depth_sum"].sin().sum()


@pytest.mark.parametrize("n,seed", [(1, 0), (40, 1), (300, 2)])
def test_fused_blend_matches_reference_values_and_gradients(n, seed):
    inputs = [t.requires_grad_() for t in scene(n, seed)]
    results = {}
    for kind in ("warp", "torch"):
        out = blend(kind, *inputs)
        results[kind] = (out, torch.autograd.grad(loss_of(out), inputs))
    (fused, g_fused), (torch_out, g_torch) = results["warp"], results["torch"]
    for key in ("rgb", "T", "depth_sum"):
        torch.testing.assert_close(fused[key], torch_out[key], atol=2e-6, rtol=1e-5)
    assert torch.equal(fused["count"], torch_out["count"])
    for a, b in zip(g_fused, g_torch):
        torch.testing.assert_close(a, b, atol=1e-4 * max(1.0, float(b.abs().max())), rtol=1e-3)


@pytest.mark.parametrize("scale", [1e-6, 0.02, 1e3])
def test_fused_projection_matches_the_reference(scale):
    from kornia.geometry.conversions import quaternion_to_rotation_matrix

    g = torch.Generator().manual_seed(9)
    n = 500
    means = torch.randn(n, 3, generator=g) * 0.3 + torch.tensor([0.0, 0.0, 0.5])
    means[:20, 2] = torch.linspace(-0.5, 0.02, 20)  # behind, on and just before the camera
    rotations = quaternion_to_rotation_matrix(torch.nn.functional.normalize(
        torch.randn(n, 4, generator=g), dim=1))
    scales = torch.rand(n, 3, generator=g) * scale + 1e-7
    cam = torch.eye(4)
    cam[:3, 3] = torch.tensor([0.01, -0.02, 0.0])
    with torch.no_grad():
        fused = splatter("warp").project(means, rotations, scales, K, cam, H, W)
        torch_ = ref.project_splats(means, rotations, scales, K, cam, H, W)
    assert torch.equal(fused.visible, torch_.visible)
    seen = torch_.visible
    assert int(seen.sum()) > 0
    torch.testing.assert_close(fused.means2d[seen], torch_.means2d[seen], atol=1e-3, rtol=1e-5)
    torch.testing.assert_close(fused.conics[seen], torch_.conics[seen], atol=1e-6, rtol=1e-3)
    torch.testing.assert_close(fused.depths, torch_.depths, atol=1e-6, rtol=1e-6)
    assert (fused.rect[seen] - torch_.rect[seen]).abs().max() <= 1  # a pixel at a .5 edge


def test_the_fused_projection_defers_to_autograd_when_a_gradient_is_needed():
    means = torch.tensor([[0.0, 0.0, 1.0]], requires_grad=True)
    out = splatter("warp").project(means, torch.eye(3)[None], torch.full((1, 3), 0.01),
                                       K, EYE, H, W)
    out.means2d.sum().backward()
    assert means.grad is not None and means.grad.abs().sum() > 0


def test_reference_gradients_match_finite_differences():
    means, cov, opacity, colors = scene(6, seed=3, spread=0.05, size=0.03, dtype=torch.float64)

    def f(means, opacity, colors):
        return loss_of(blend("torch", means, cov, opacity, colors, height=10, width=12,
                             K=torch.tensor([[12.0, 0, 6], [0, 12, 5], [0, 0, 1]])))
    assert torch.autograd.gradcheck(f, (means.requires_grad_(), opacity.requires_grad_(),
                                        colors.requires_grad_()), eps=1e-7, atol=1e-5)


def test_one_opaque_gaussian_is_analytic():
    """At the centre of an isotropic splat of opacity o: alpha = o, rgb = o c + (1 - o) bg."""
    means = torch.tensor([[0.0, 0.0, 1.0]])
    cov = torch.eye(3)[None] * 0.05 ** 2
    out = blend("warp", means, cov, torch.tensor([0.6]), torch.tensor([[1.0, 0.5, 0.0]]),
                height=41, width=41, K=torch.tensor([[40.0, 0, 20.5], [0, 40.0, 20.5], [0, 0, 1]]))
    centre = 20 * 41 + 20
    expected = 0.6 * torch.tensor([1.0, 0.5, 0.0]) + 0.4 * BG
    torch.testing.assert_close(out["rgb"][centre], expected, atol=1e-6, rtol=0)
    assert out["T"][centre].item() == pytest.approx(0.4, abs=1e-6)
    assert out["depth_sum"][centre].item() == pytest.approx(0.6, abs=1e-6)


def test_front_to_back_order_and_early_termination():
    """Five splats of opacity 0.95 at one pixel, nearest first: the nearest one's colour wins,
    and the pixel stops before the fourth (transmittance 0.05^4 < 1e-4 would follow it)."""
    cov = torch.eye(3)[None].repeat(5, 1, 1) * 0.05 ** 2
    means = torch.tensor([[0.0, 0.0, z] for z in (2.0, 1.0, 3.0, 4.0, 5.0)])
    colors = torch.eye(3)[[0, 1, 2, 2, 2]]
    Kc = torch.tensor([[40.0, 0, 20.5], [0, 40.0, 20.5], [0, 0, 1]])
    for kind in ("warp", "torch"):
        out = blend(kind, means, cov, torch.full((5,), 0.95), colors, 41, 41, Kc)
        centre = 20 * 41 + 20
        assert int(out["count"][centre]) == 3
        rgb = out["rgb"][centre]
        assert rgb[1] == pytest.approx(0.95, abs=1e-3)
        assert rgb[0] == pytest.approx(0.95 * 0.05 + 0.05 ** 3 * 0.1, abs=1e-6)  # + T bg


@pytest.mark.parametrize("z", [-1.0, 0.0, 0.005])
def test_a_gaussian_behind_or_on_the_camera_plane_is_culled(z):
    means = torch.tensor([[0.0, 0.0, z], [0.0, 0.0, 1.0]], requires_grad=True)
    cov = torch.eye(3)[None].repeat(2, 1, 1) * 0.01
    for kind in ("warp", "torch"):
        out = blend(kind, means, cov, torch.tensor([0.9, 0.5]), torch.ones(2, 3))
        assert torch.isfinite(out["rgb"]).all() and torch.isfinite(out["T"]).all()
        projected = ref.project(means, cov, K, EYE, H, W)
        assert not bool(projected.visible[0])
        grad, = torch.autograd.grad(loss_of(out), [means])
        assert torch.isfinite(grad).all() and grad[0].abs().max() == 0


@pytest.mark.parametrize("scale", [1e-6, 1e3])
def test_tiny_and_huge_scales_stay_finite(scale):
    means = torch.tensor([[0.0, 0.0, 1.0], [0.05, 0.0, 1.2]])
    cov = torch.eye(3)[None].repeat(2, 1, 1) * scale ** 2
    for kind in ("warp", "torch"):
        out = blend(kind, means, cov, torch.tensor([0.8, 0.8]), torch.ones(2, 3))
        assert torch.isfinite(out["rgb"]).all()
    projected = ref.project(means, cov, K, EYE, H, W)
    if scale < 1:  # the low-pass keeps a sub-pixel splat one pixel wide
        assert (projected.rect[:, 1] - projected.rect[:, 0]).max() <= 4
    else:  # a huge one covers the whole view
        assert projected.rect[0].tolist() == [0, W, 0, H]


def test_opacity_zero_draws_nothing_and_one_is_clamped():
    means, cov, _, colors = scene(20, seed=4)
    for kind in ("warp", "torch"):
        empty = blend(kind, means, cov, torch.zeros(20), colors)
        torch.testing.assert_close(empty["rgb"], BG.expand(H * W, 3))
        assert int(empty["count"].sum()) == 0
        full = blend(kind, means, cov, torch.ones(20), colors)
        assert float(full["T"].min()) >= ref.T_MIN * 0.999


def test_zero_gaussians_render_the_background():
    for kind in ("warp", "torch"):
        out = blend(kind, torch.zeros(0, 3), torch.zeros(0, 3, 3), torch.zeros(0),
                    torch.zeros(0, 3))
        torch.testing.assert_close(out["rgb"], BG.expand(H * W, 3))
        assert float(out["T"].min()) == 1.0


def test_a_band_holding_thousands_of_splats_matches_the_reference():
    means, cov, opacity, colors = scene(3000, seed=5, spread=0.01, size=0.01)
    opacity = opacity * 0.05  # faint: every pixel blends hundreds before it stops
    fused, reference = blend("warp", means, cov, opacity, colors), \
        blend("torch", means, cov, opacity, colors)
    assert int(fused["count"].max()) > 200
    torch.testing.assert_close(fused["rgb"], reference["rgb"], atol=1e-5, rtol=1e-4)


def test_pairs_over_the_limit_are_refused_before_allocation(monkeypatch):
    means, cov, opacity, colors = scene(50, seed=6, size=0.2)
    monkeypatch.setattr(ref, "MAX_PAIRS", 10)
    with pytest.raises(InputError, match="pairs"):
        blend("warp", means, cov, opacity, colors)


def test_rasterise_refuses_more_splats_than_the_cap_and_reports_ray_depth():
    means, cov, opacity, colors = scene(30, seed=7)
    splats = Splats(means, torch.eye(3).expand(30, 3, 3), torch.full((30, 3), 0.01), opacity,
                    ((colors - 0.5) / 0.28209479177387814)[:, None, :])
    with pytest.raises(InputError, match="exceed the limit"):
        rasterise(splats, K, EYE, H, W, BG, splatter("warp"), max_splats=29)
    # one splat straight ahead at distance 1 along a slanted pixel ray: depth is the distance
    one = Splats(torch.tensor([[0.3, 0.0, 1.0]]), torch.eye(3)[None], torch.full((1, 3), 0.05),
                 torch.tensor([0.9]), torch.zeros(1, 1, 3))
    out = rasterise(one, K, EYE, H, W, BG, splatter("warp"), max_splats=1)
    row, col = 12, int(20 + 40 * 0.3)  # the projected centre's pixel
    ray = torch.tensor([(col + 0.5 - 20) / 40, (row + 0.5 - 12) / 40, 1.0])
    assert out["depth"][row, col].item() == pytest.approx(float(ray.norm()), rel=1e-5)


def test_sh_degree_one_turns_with_the_view():
    sh = torch.zeros(1, 4, 3)
    sh[0, 3] = 1.0  # the -x coefficient
    left, right = sh_colors(sh, torch.tensor([[-1.0, 0, 0]])), \
        sh_colors(sh, torch.tensor([[1.0, 0, 0]]))
    assert left[0, 0] > 0.5 > right[0, 0]
    assert sh_colors(sh[:, :1], torch.tensor([[1.0, 0, 0]]))[0, 0] == pytest.approx(0.5)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device on this machine")
def test_fused_blend_on_cuda_matches_cpu():
    inputs = scene(200, seed=8)
    cpu = blend("warp", *inputs)
    gpu = blend("warp", *[t.cuda() for t in inputs], K=K.cuda(), cam=EYE.cuda(), bg=BG.cuda())
    torch.testing.assert_close(gpu["rgb"].cpu(), cpu["rgb"], atol=1e-5, rtol=1e-4)
    assert math.isclose(float(gpu["T"].sum()), float(cpu["T"].sum()), rel_tol=1e-5)
