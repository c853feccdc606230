"""The fused marchers (framework/kernels/march.py). Baked field: the Warp kernel against its
torch reference (same rule, every step tested, no DDA), and against the product path it fuses
(OccupancySampler with early termination -> the frame's warp grid -> BakedField -> composite); rays
that miss, rays along grid faces, opaque densities, empty grids, bad input. In rounds (a field
evaluated in torch between kernels): against the baked kernel and the sampler path."""

import dataclasses
import math

import pytest
import torch

from framework.core import registry
from framework.rendering import compositing as render
from framework.geometry import grid
from framework.core.contracts import Deformer, Rays
from framework.core.discovery import load_plugins
from framework.core.errors import InputError
from framework.kernels.march import BAKED_MARCHERS, march_rounds
from framework.geometry.warp_lattice import FrameWarp, WarpLattice, lattice_cells

load_plugins()

AABB = torch.tensor([-1.0, -1.2, -1.0, 1.0, 1.2, 1.1])
OCC_RES, BAKED_RES, F = 16, 20, 5
RADII = torch.tensor([0.55, 0.7, 0.6])


def ellipsoid(x):
    return (x / RADII).norm(dim=-1)


class Twist(Deformer):
    """A smooth observed -> canonical warp (a twist about y plus a shift)."""

    def forward(self, x, code):
        a = 0.3 * x[:, 1]
        c, s = torch.cos(a), torch.sin(a)
        return torch.stack([c * x[:, 0] - s * x[:, 2], x[:, 1] + 0.02,
                            s * x[:, 0] + c * x[:, 2]], dim=1), {}


def scene(density_scale=30.0, occ_res=OCC_RES):
    """Occupancy sampler (a shell around a head-like ellipsoid) and a baked field whose raw
    density falls off from the ellipsoid's centre, with random features."""
    sampler = registry.build("sampler", {"name": "occupancy", "resolution": occ_res,
                                         "num_steps": 96}, aabb=AABB)
    centres = sampler.cell_points(torch.arange(occ_res ** 3))
    r = ellipsoid(centres)
    sampler.set_occupied((r < 1.25) & (r > 0.45))
    field = registry.build("field", {"name": "baked", "resolution": BAKED_RES, "feature_dim": F,
                                     "dir_encoder": None, "code_encoder": None,
                                     "color_code": False}, aabb=AABB, code_dim=0)
    size = (AABB[3:] - AABB[:3]) / BAKED_RES
    cells = torch.arange(BAKED_RES ** 3)
    ijk = torch.stack([cells // BAKED_RES ** 2, (cells // BAKED_RES) % BAKED_RES,
                       cells % BAKED_RES], 1)
    keep = ellipsoid(AABB[:3] + (ijk + 0.5) * size) < 1.3
    vertices = grid.cell_vertices(cells[keep], BAKED_RES)
    points = grid.vertex_points(vertices, AABB, BAKED_RES)
    g = torch.Generator().manual_seed(0)
    field.set_tables(vertices, (1.0 - ellipsoid(points)) * density_scale,
                     torch.randn(len(vertices), F, generator=g))
    return sampler, field


def camera_rays(size=24, origin=(0.1, 0.05, -2.6)):
    """A pinhole view of the head (its corners miss the box) plus rays that miss outright."""
    u, v = torch.meshgrid(torch.arange(size) + 0.5, torch.arange(size) + 0.5, indexing="xy")
    d = torch.stack([(u - size / 2) / (size * 1.5), (v - size / 2) / (size * 1.5),
                     torch.ones_like(u)], -1).reshape(-1, 3)
    o = torch.tensor(origin).expand_as(d)
    miss_d = torch.tensor([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    miss_o = torch.tensor([[0.0, 0.0, -2.6], [-3.0, 2.0, 0.0], [1.5, -3.0, 0.0]])
    return torch.cat([o, miss_o]), torch.cat([d, miss_d])


def face_rays():
    """Axis-parallel rays lying exactly on occupancy and baked lattice planes (and through
    lattice vertices), and diagonal rays through lattice vertices."""
    lo, hi = AABB[:3], AABB[3:]
    occ_planes = lo[:2] + torch.arange(3, 14)[:, None] * (hi[:2] - lo[:2]) / OCC_RES
    baked_planes = lo[:2] + torch.arange(4, 17)[:, None] * (hi[:2] - lo[:2]) / BAKED_RES
    xy = torch.cat([torch.cartesian_prod(occ_planes[:, 0], occ_planes[::3, 1]),
                    torch.cartesian_prod(baked_planes[::2, 0], baked_planes[::2, 1])])
    o = torch.cat([xy, torch.full((len(xy), 1), -2.0)], 1)
    d = torch.tensor([0.0, 0.0, 1.0]).expand_as(o)
    diag = torch.tensor([1.0, 1.0, 1.0]) / math.sqrt(3)
    corners = torch.stack([lo + (hi - lo) * k / OCC_RES for k in (3, 5, 8)])
    return torch.cat([o, corners - 3 * diag]), torch.cat([d, diag.expand(3, 3)])


def unit(d):
    return d / d.norm(dim=1, keepdim=True)


def march(origins, dirs, sampler, field, backend="warp", warp=None):
    n = len(origins)
    rays = Rays(origins, unit(dirs), torch.zeros(n), torch.full((n,), math.inf))
    return BAKED_MARCHERS[backend](rays, sampler, field.sparse_grid(), warp)


def assert_close_depth(depth, opacity, ref_depth, ref_opacity, atol=1e-5):
    """Depth where a ray is visible; elsewhere ``depth = sum w t / 1e-10`` scales with the
    weights' rounding (a ray of opacity 1e-11 has no meaningful depth), so there the weighted
    depth sum is compared."""
    seen = ref_opacity > 1e-4
    torch.testing.assert_close(depth[seen], ref_depth[seen], atol=atol, rtol=0)
    torch.testing.assert_close(depth * opacity.clamp(min=1e-10),
                               ref_depth * ref_opacity.clamp(min=1e-10), atol=atol, rtol=0)


def assert_same(a, b, atol=1e-5):
    assert torch.equal(a.samples, b.samples)
    for key in ("features", "opacity"):
        torch.testing.assert_close(getattr(a, key), getattr(b, key), atol=atol, rtol=0,
                                   msg=key)
    assert_close_depth(a.depth, a.opacity, b.depth, b.opacity, atol)


def prepared_warp(sampler, res=None):
    """One frame's warp grid of the Twist over the sampler's occupied cells (on a lattice of
    ``res`` cells per side; None: the occupancy grid's own)."""
    return WarpLattice.of(sampler, res).sample(lambda x: Twist()(x, None)[0])


@pytest.mark.parametrize("lattice_res", [3, 5, 7, 16])
def test_a_coarse_lattice_stores_every_cell_an_occupied_cell_touches(lattice_res):
    """Every point of an occupied cell (jittered, and just inside its corners: a point on a
    face belongs to the next cell, as for the marcher) interpolates from 8 stored
    vertices of the coarse lattice (no row 0), also where the lattice does not divide the
    grid (16 cells over 3, 5, 7)."""
    sampler, _ = scene()
    lattice = WarpLattice.of(sampler, lattice_res)
    assert lattice.res == lattice_res
    cells = torch.nonzero(sampler.occupied).squeeze(1)
    centres = sampler.cell_points(cells)
    size = (AABB[3:] - AABB[:3]) / OCC_RES
    corners = centres[:, None] + (grid.CORNERS - 0.5) * size * (1 - 1e-4)  # just inside
    x = torch.cat([sampler.cell_points(cells.repeat(4), jitter=True), corners.reshape(-1, 3)])
    rows, _ = grid.trilinear_corners(x, lattice.aabb, lattice.res, lattice.index)
    assert (rows > 0).all()
    stored = lattice_cells(sampler.occupied, OCC_RES, lattice_res)
    assert len(stored) < lattice_res ** 3 or lattice_res < 5  # a shell, not the whole box


@pytest.mark.parametrize("with_warp", [False, True], ids=["rigid", "warp_grid"])
def test_the_macro_level_skips_only_empty_space(with_warp):
    """At 32^3 the DDA's macro cells (8^3 cells each) are partly empty: the kernel, jumping
    over whole empty macro cells, keeps exactly the reference's samples (every step tested)."""
    from framework.kernels.march import MACRO_FACTOR

    sampler, field = scene(occ_res=32)
    macro = sampler.occupied_blocks(MACRO_FACTOR)
    assert 0 < int(macro.sum()) < len(macro)  # some macro cells empty, some not
    blocks = sampler.occupied.reshape(4, 8, 4, 8, 4, 8).permute(0, 2, 4, 1, 3, 5)
    assert torch.equal(macro, blocks.reshape(64, -1).any(1))
    warp = prepared_warp(sampler, 8) if with_warp else None
    for o, d in (camera_rays(), face_rays()):
        fast = march(o, d, sampler, field, warp=warp)
        assert_same(fast, march(o, d, sampler, field, "torch", warp=warp))
    assert (fast.samples > 0).any()


def test_the_lattice_never_exceeds_the_grid():
    sampler, _ = scene()
    assert WarpLattice.of(sampler, 10 * OCC_RES).res == OCC_RES


@pytest.mark.parametrize("with_warp", [False, True, 5], ids=["rigid", "warp_grid",
                                                             "coarse_warp_grid"])
def test_kernel_matches_the_torch_reference(with_warp):
    sampler, field = scene()
    warp = prepared_warp(sampler, 5 if with_warp == 5 else None) if with_warp else None
    o, d = camera_rays()
    fast = march(o, d, sampler, field, warp=warp)
    ref = march(o, d, sampler, field, "torch", warp=warp)
    assert_same(fast, ref)
    hit = fast.opacity > 0.5
    assert hit.float().mean() > 0.2 and (fast.samples[hit] > 1).all()  # a real workload
    assert (fast.samples[-3:] == 0).all() and (fast.opacity[-3:] == 0).all()  # the misses


@pytest.mark.parametrize("with_warp", [False, True], ids=["rigid", "warp_grid"])
def test_the_rule_is_the_samplers_and_the_deferred_compositor(with_warp):
    """The fused kernel == OccupancySampler.sample (inference, early termination through the
    same density) + the deferred path's lookup and composite."""
    sampler, field = scene()
    warp = prepared_warp(sampler) if with_warp else None
    o, d = camera_rays(20)
    d = unit(d)

    def canonical(x):
        return x if warp is None else warp.apply(x)
    rays = Rays(o, d, torch.zeros(len(o)), torch.full((len(o),), math.inf))
    samples = sampler.sample(rays, training=False,
                             density_fn=lambda x: field.density(canonical(x)))
    with torch.no_grad():
        sigma, features = field.lookup(canonical(samples.positions))
    out = render.composite(sigma, torch.zeros(len(sigma), 3), samples, 0.0)
    acc = torch.zeros(len(o), F).index_add_(0, samples.ray_indices,
                                           out["weights"][:, None] * features)
    counts = torch.bincount(samples.ray_indices, minlength=len(o)).int()
    fast = march(o, d, sampler, field, warp=warp)
    assert torch.equal(fast.samples, counts)
    torch.testing.assert_close(fast.features, acc, atol=1e-5, rtol=0)
    torch.testing.assert_close(fast.opacity, out["opacity"], atol=1e-5, rtol=0)
    assert_close_depth(fast.depth, fast.opacity, out["depth"], out["opacity"])


def test_rays_along_grid_faces_and_through_vertices():
    sampler, field = scene()
    o, d = face_rays()
    fast = march(o, d, sampler, field)
    assert_same(fast, march(o, d, sampler, field, "torch"))
    assert (fast.samples > 0).sum() > len(o) // 2


def test_opaque_densities_stop_at_the_first_sample():
    sampler, field = scene()
    with torch.no_grad():
        field.density_table[1:] = math.log(1e30)  # sigma = 1e30 wherever something is stored
    o, d = camera_rays()
    fast = march(o, d, sampler, field)  # sigma clamps to exp(15): opaque within one step
    assert_same(fast, march(o, d, sampler, field, "torch"))
    hit = fast.samples > 0
    assert hit.any() and (fast.samples[hit] == 1).all()
    torch.testing.assert_close(fast.opacity[hit], torch.ones(int(hit.sum())))


def test_early_termination_threshold_is_the_grids():
    sampler, field = scene(density_scale=8.0)  # translucent: rays run deep
    o, d = camera_rays()
    sampler.early_stop_eps = 0.2
    loose = march(o, d, sampler, field)
    assert_same(loose, march(o, d, sampler, field, "torch"))
    sampler.early_stop_eps = 0.0
    tight = march(o, d, sampler, field)
    assert (loose.samples <= tight.samples).all() and (loose.samples < tight.samples).any()
    assert (1 - loose.opacity[loose.samples < tight.samples] < 0.2).all()


def test_empty_grids_and_no_rays():
    sampler, field = scene()
    o, d = camera_rays(8)
    sampler.set_occupied(torch.zeros_like(sampler.occupied))
    for backend in ("warp", "torch"):
        out = march(o, d, sampler, field, backend)
        assert out.features.shape == (len(o), F) and torch.count_nonzero(out.samples) == 0
    sampler, empty = scene(density_scale=0.0)
    with torch.no_grad():
        empty.index.zero_()  # nothing stored: every lookup is the empty row
    out = march(o, d, sampler, empty)
    assert (out.samples > 0).any() and out.opacity.max() < 1e-9
    none = march(torch.zeros(0, 3), torch.ones(0, 3), sampler, field)
    assert none.features.shape == (0, F) and none.samples.shape == (0,)


def test_a_field_without_features_still_composites():
    sampler, field = scene()
    o, d = camera_rays(8)
    full = march(o, d, sampler, field)
    with torch.no_grad():
        field.feature_table = torch.nn.Parameter(field.feature_table[:, :0])
    bare = march(o, d, sampler, field)
    assert bare.features.shape == (len(o), 0)
    assert torch.equal(bare.samples, full.samples) and torch.equal(bare.opacity, full.opacity)


def test_split_over_cpu_threads_matches_one_thread():
    sampler, field = scene()
    o, d = camera_rays(72)  # > 4096 rays: split into ranges
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = march(o, d, sampler, field)
        torch.set_num_threads(2)
        two = march(o, d, sampler, field)
    finally:
        torch.set_num_threads(threads)
    assert_same(one, two, atol=0)


def test_bad_input():
    sampler, field = scene()
    o, d = camera_rays(4)
    with pytest.raises(InputError, match="rays.directions: expected shape"):
        march(o, d[:-1], sampler, field)
    for backend in ("warp", "torch"):
        bad = o.clone()
        bad[0, 0] = float("nan")
        with pytest.raises(InputError, match="rays contain NaN or inf"):
            march(bad, d, sampler, field, backend)
        with pytest.raises(InputError, match="rays contain NaN or inf"):
            rounds(bad, d, sampler, field.lookup, F)
    warp = prepared_warp(sampler)
    broken = FrameWarp(dataclasses.replace(warp.lattice, index=warp.lattice.index[:-1]),
                       warp.table)
    with pytest.raises(InputError, match="warp.lattice.index: expected shape"):
        march(o, d, sampler, field, warp=broken)
    with pytest.raises(InputError, match="cone_angle"):
        sampler.cone_angle = 0.01
        march(o, d, sampler, field)
    sampler.cone_angle = 0.0


# --- in rounds -------------------------------------------------------------------------------
def rounds(origins, dirs, sampler, field_fn, num_values, **kw):
    n = len(origins)
    rays = Rays(origins, unit(dirs), torch.zeros(n), torch.full((n,), math.inf))
    return march_rounds(rays, sampler, field_fn, num_values, **kw)


@pytest.mark.parametrize("per_round", [1, 8])
@pytest.mark.parametrize("with_warp", [False, True], ids=["rigid", "warp_grid"])
def test_rounds_with_the_baked_lookup_equal_the_fused_kernel(with_warp, per_round):
    sampler, field = scene()
    warp = prepared_warp(sampler) if with_warp else None

    def baked(x, ray_ids):
        return field.lookup(x if warp is None else warp.apply(x))
    o, d = camera_rays()
    assert_same(rounds(o, d, sampler, baked, F, samples_per_round=per_round),
                march(o, d, sampler, field, warp=warp))


def test_rounds_equal_the_sampler_path_for_a_view_dependent_field():
    sampler, _ = scene()
    o, d = camera_rays(20)
    d = unit(d)

    def sigma_of(x):
        return 40.0 * torch.relu(1.0 - ellipsoid(x)) + 0.5 * torch.relu(1.1 - ellipsoid(x))

    def nerf(x, ray_ids):  # colour depends on the point and on the ray's direction
        return sigma_of(x), torch.sigmoid(torch.cat([x, d[ray_ids, :1]], 1) * 3)[:, :3]
    rays = Rays(o, d, torch.zeros(len(o)), torch.full((len(o),), math.inf))
    samples = sampler.sample(rays, training=False, density_fn=sigma_of)
    sigma, rgb = nerf(samples.positions, samples.ray_indices)
    ref = render.composite(sigma, rgb, samples, 0.0)
    out = rounds(o, d, sampler, nerf, 3, samples_per_round=3)
    assert torch.equal(out.samples, torch.bincount(samples.ray_indices, minlength=len(o)).int())
    torch.testing.assert_close(out.features, ref["rgb"], atol=1e-5, rtol=0)
    torch.testing.assert_close(out.opacity, ref["opacity"], atol=1e-5, rtol=0)
    assert_close_depth(out.depth, out.opacity, ref["depth"], ref["opacity"])
    assert (out.samples[ref["opacity"] > 0.99] < 40).all()  # early termination took effect


def test_rounds_check_the_field_output():
    sampler, _ = scene()
    o, d = camera_rays(6)
    with pytest.raises(InputError, match="values"):
        rounds(o, d, sampler, lambda x, r: (x[:, 0].abs(), x), 2)
    with pytest.raises(InputError, match="NaN"):
        rounds(o, d, sampler, lambda x, r: (x[:, 0] * float("nan"), x), 3)
    with pytest.raises(InputError, match=">= 0"):
        rounds(o, d, sampler, lambda x, r: (-x[:, 0].abs() - 1, x), 3)
    with pytest.raises(InputError, match="samples_per_round"):
        rounds(o, d, sampler, lambda x, r: (x[:, 0].abs(), x), 3, samples_per_round=0)
