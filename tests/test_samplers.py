"""Ray-box intersection, uniform and occupancy-grid samplers."""

import math

import pytest
import torch

from framework.core import registry
from framework.core.contracts import Rays
from framework.core.discovery import load_plugins
from framework.core.errors import ConfigError, InputError
from framework.geometry.aabb import check_aabb, ray_aabb
from framework.rendering.compositing import composite, transmittance

load_plugins()

AABB = torch.tensor([-1.0, -1.0, -1.0, 1.0, 1.0, 1.0])
RADIUS, EDGE = 0.5, 0.005


def sphere_density(x):
    """A sphere of radius 0.5 with a soft edge: sparse in its box, like a head."""
    return 200.0 * torch.sigmoid((RADIUS - x.norm(dim=-1)) / EDGE)


def camera_rays(n=24, distance=3.0, spread=0.45, dtype=torch.float32):
    """A pinhole fan of ``n x n`` rays from ``(0, 0, -distance)`` towards the origin."""
    u = torch.linspace(-spread, spread, n, dtype=dtype)
    grid = torch.stack(torch.meshgrid(u, u, indexing="ij"), -1).reshape(-1, 2)
    d = torch.nn.functional.normalize(torch.cat([grid, torch.ones(len(grid), 1, dtype=dtype)], 1),
                                      dim=1)
    o = torch.tensor([0.0, 0.0, -distance], dtype=dtype).expand_as(d).contiguous()
    return Rays(o, d, torch.full((len(d),), 0.1, dtype=dtype),
                torch.full((len(d),), 10.0, dtype=dtype))


def sampler(name, **cfg):
    return registry.build("sampler", {"name": name, **cfg}, aabb=AABB)


def check_packing(samples, rays):
    """Per ray contiguous, ordered, inside [near, far] and the box, positions on the ray."""
    r = samples.ray_indices
    assert (r[1:] >= r[:-1]).all()
    same = r[1:] == r[:-1]
    assert (samples.t_starts[1:][same] >= samples.t_ends[:-1][same] - 1e-5).all()
    assert (samples.t_ends >= samples.t_starts).all()
    assert (samples.t_starts >= rays.near[r] - 1e-6).all() and (samples.t_ends <= rays.far[r]).all()
    expect = rays.origins[r] + rays.directions[r] * (
        (samples.positions - rays.origins[r]) * rays.directions[r]).sum(1, keepdim=True)
    torch.testing.assert_close(samples.positions, expect, atol=1e-5, rtol=0)
    assert (samples.positions.abs() <= 1 + 1e-5).all()


# --- ray / box ---------------------------------------------------------------------------
def test_ray_aabb_analytic_hits_misses_and_parallel_rays():
    o = torch.tensor([[-3.0, 0.0, 0.0], [0.0, 0.0, 0.0], [-3.0, 2.0, 0.0], [-3.0, 1.0, 0.0],
                      [0.5, 0.5, -4.0]])
    d = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [1.0, 0.0, 0.0],
                      [0.0, 0.0, 1.0]])
    t0, t1 = ray_aabb(o, d, AABB)
    torch.testing.assert_close(t0, torch.tensor([2.0, -1.0, math.inf, 2.0, 3.0]))
    torch.testing.assert_close(t1, torch.tensor([4.0, 1.0, -math.inf, 4.0, 5.0]))
    assert (t0 > t1).tolist() == [False, False, True, False, False]  # ray 2 misses
    diag = torch.nn.functional.normalize(torch.tensor([[1.0, 1.0, 1.0]]), dim=1)
    t0, t1 = ray_aabb(-2 * diag * math.sqrt(3), diag, AABB)
    torch.testing.assert_close(t1 - t0, torch.tensor([2 * math.sqrt(3)]))


def test_check_aabb_rejects_bad_boxes():
    with pytest.raises(ConfigError, match="6 numbers"):
        check_aabb(torch.zeros(4))
    with pytest.raises(ConfigError, match="max > min"):
        check_aabb(torch.tensor([0.0, 0, 0, 1, -1, 1]))


# --- uniform -----------------------------------------------------------------------------
def test_uniform_eval_is_midpoints_of_equal_intervals_inside_the_box():
    rays = camera_rays(6)
    s = sampler("uniform", num_samples=16).sample(rays, training=False)
    check_packing(s, rays)
    counts = torch.bincount(s.ray_indices, minlength=len(rays))
    assert set(counts.tolist()) == {16}
    t0, t1 = ray_aabb(rays.origins, rays.directions, AABB)
    torch.testing.assert_close(s.t_starts.view(-1, 16)[:, 0], t0)
    torch.testing.assert_close(s.t_ends.view(-1, 16)[:, -1], t1)
    lengths = (s.t_ends - s.t_starts).view(-1, 16)
    torch.testing.assert_close(lengths, lengths[:, :1].expand_as(lengths))
    again = sampler("uniform", num_samples=16).sample(rays, training=False)
    torch.testing.assert_close(again.positions, s.positions, atol=0, rtol=0)


def test_uniform_training_jitters_inside_each_interval():
    rays = camera_rays(4)
    smp = sampler("uniform", num_samples=8)
    a, b = smp.sample(rays, training=True), smp.sample(rays, training=True)
    assert not torch.allclose(a.positions, b.positions)
    t = ((a.positions - rays.origins[a.ray_indices]) * rays.directions[a.ray_indices]).sum(1)
    assert ((t >= a.t_starts - 1e-5) & (t <= a.t_ends + 1e-5)).all()
    torch.testing.assert_close(a.t_starts, b.t_starts)  # the intervals do not move


def test_uniform_rays_missing_the_box_or_clipped_by_far_get_no_samples():
    o = torch.tensor([[0.0, 5.0, -3.0], [0.0, 0.0, -3.0]])
    d = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    rays = Rays(o, d, torch.tensor([0.0, 0.0]), torch.tensor([10.0, 1.5]))  # far before the box
    s = sampler("uniform").sample(rays, training=False)
    assert len(s) == 0 and s.n_rays == 2 and s.positions.shape == (0, 3)
    out = composite(torch.zeros(0), torch.zeros(0, 3), s, 0.25)
    torch.testing.assert_close(out["rgb"], torch.full((2, 3), 0.25))


def test_samplers_reject_bad_rays():
    rays = camera_rays(2)
    bad = Rays(rays.origins.clone(), rays.directions, rays.near, rays.far)
    bad.origins[0, 1] = float("nan")
    for name in ("uniform", "occupancy"):
        with pytest.raises(InputError, match="rays.origins"):
            sampler(name, resolution=8).sample(bad, training=False) if name == "occupancy" \
                else sampler(name).sample(bad, training=False)
    with pytest.raises(InputError, match="rays.near"):
        sampler("uniform").sample(Rays(rays.origins, rays.directions, rays.near[:2], rays.far),
                                  training=False)


# --- occupancy ---------------------------------------------------------------------------
def warm_up(smp, updates=64):
    """Warm-up updates (every cell, each at a fresh random point): one random point per cell
    misses cells the sharp surface only grazes; the decay-max over updates finds them."""
    for step in range(updates):
        smp.update(step * smp.cfg.update_every, sphere_density)
    return smp


@pytest.fixture(scope="module")
def fitted_state():
    torch.manual_seed(0)
    return warm_up(sampler("occupancy", resolution=32, num_steps=128,
                           warmup_steps=10 ** 6)).state_dict()


@pytest.fixture
def grid(fitted_state):
    """A 32^3 grid warmed up on the sphere (computed once per module)."""
    smp = sampler("occupancy", resolution=32, num_steps=128)
    smp.load_state_dict(fitted_state)
    return smp


def test_occupancy_before_any_update_marches_the_whole_box_at_fixed_steps():
    rays = camera_rays(5)
    smp = sampler("occupancy", resolution=16, num_steps=64)
    s = smp.sample(rays, training=False)
    check_packing(s, rays)
    t0, t1 = ray_aabb(rays.origins, rays.directions, AABB)
    dt = 2 * math.sqrt(3) / 64
    total = torch.zeros(len(rays)).index_add(0, s.ray_indices, s.t_ends - s.t_starts)
    torch.testing.assert_close(total, t1 - t0, atol=1e-4, rtol=0)  # no gaps
    inner = (s.t_ends - s.t_starts)[1:-1]
    assert ((inner - dt).abs() < 1e-4).float().mean() > 0.9  # all but clipped end steps


def test_occupancy_grid_finds_the_sphere(grid):
    smp = grid
    half_diagonal = math.sqrt(3) / 32
    # beyond r_thin, sigma * dt < 0.01 (the threshold) everywhere in the cell
    r_thin = RADIUS + EDGE * math.log(200.0 * smp.step_size / 0.01 - 1)
    r = smp.cell_points(torch.arange(32 ** 3)).norm(dim=1)
    occ = smp.occupied
    assert occ[r < RADIUS - half_diagonal].all()  # cells inside are occupied
    assert not occ[r > r_thin + half_diagonal].any()  # cells outside the soft edge are empty
    assert smp.occupied_fraction < 4 / 3 * math.pi * (r_thin + half_diagonal) ** 3 / 8 < 0.25
    assert len(smp.occupied_cell_centers()) == int(occ.sum())
    assert smp.is_occupied(torch.tensor([[0.0, 0.0, 0.0], [0.9, 0.9, 0.9], [3.0, 0, 0]])).tolist() \
        == [True, False, False]


def test_occupancy_samples_only_occupied_cells_and_renders_like_full_marching():
    rays = camera_rays(16)
    smp = sampler("occupancy", resolution=32, num_steps=256, warmup_steps=10 ** 6)
    full = smp.sample(rays, training=False)  # before any update: every cell, same steps
    s = warm_up(smp).sample(rays, training=False)
    check_packing(s, rays)
    assert smp.is_occupied(s.positions).all()
    colour = lambda x: 0.5 + 0.5 * torch.tanh(3 * x)  # noqa: E731
    img = composite(sphere_density(s.positions), colour(s.positions), s)["rgb"]
    img_full = composite(sphere_density(full.positions), colour(full.positions), full)["rgb"]
    assert (img - img_full).abs().max() < 0.01
    assert len(s) < 0.1 * len(full)


def test_occupancy_marches_only_the_occupied_box_and_nothing_when_empty(grid):
    box = grid.occupied_box()
    centers = grid.occupied_cell_centers()
    torch.testing.assert_close(box, torch.cat([centers.amin(0), centers.amax(0)])
                               + torch.tensor([-1.0, -1, -1, 1, 1, 1]) / 32)
    rays = camera_rays(8)
    s = grid.sample(rays, training=False)
    assert ((s.positions >= box[:3] - 1e-5) & (s.positions <= box[3:] + 1e-5)).all()
    empty = sampler("occupancy", resolution=8)
    empty.update(0, lambda x: torch.zeros(len(x)))
    assert empty.occupied_box() is None and empty.occupied_fraction == 0
    s = empty.sample(rays, training=True)
    assert len(s) == 0 and s.n_rays == len(rays)


def test_occupancy_early_termination_drops_only_invisible_samples(grid):
    rays = camera_rays(12)
    smp = grid
    full = smp.sample(rays, training=False)
    evaluated = []
    counting = lambda x: evaluated.append(len(x)) or sphere_density(x)  # noqa: E731
    cut = smp.sample(rays, training=False, density_fn=counting)
    assert len(cut) < 0.6 * len(full)
    assert len(cut) <= sum(evaluated) < 0.8 * len(full)  # steps behind the surface: not evaluated
    # the same samples as terminating on the transmittance of every step in one pass
    tau = sphere_density(full.positions) * (full.t_ends - full.t_starts)
    one_pass = transmittance(tau, full.ray_indices) >= smp.cfg.early_stop_eps
    assert torch.equal(cut.t_starts, full.t_starts[one_pass])
    colour = lambda x: 0.5 + 0.5 * torch.sin(5 * x)  # noqa: E731
    a = composite(sphere_density(full.positions), colour(full.positions), full)
    b = composite(sphere_density(cut.positions), colour(cut.positions), cut)
    assert (a["rgb"] - b["rgb"]).abs().max() < 1e-4 * 3
    # training never terminates early (the gradient needs every sample)
    train = smp.sample(rays, training=True, density_fn=sphere_density)
    assert len(train) > len(cut)


def test_occupancy_update_schedule_decay_max_and_threshold():
    smp = sampler("occupancy", resolution=8, update_every=4, warmup_steps=8, update_fraction=0.1)
    smp.update(3, sphere_density)  # not a multiple of update_every: nothing happens
    assert smp.thickness.abs().sum() == 0 and smp.occupied.all()
    smp.update(0, lambda x: 1.0 + x[:, 0] ** 2)
    before = smp.thickness.clone()
    assert (before > 0).all()  # warm-up: every cell was looked at
    smp.update(8, lambda x: torch.zeros(len(x)))  # after warm-up: a subset, decayed by 0.95
    changed = smp.thickness != before
    assert 0 < int(changed.sum()) <= 2 * int(0.1 * 512)
    torch.testing.assert_close(smp.thickness[changed], before[changed] * 0.95)
    thr = min(0.01, float(smp.thickness.mean()))
    assert torch.equal(smp.occupied, smp.thickness > thr)


def test_occupancy_state_round_trips_through_state_dict(grid):
    smp = grid
    fresh = sampler("occupancy", resolution=32, num_steps=128)
    assert fresh.occupied.all()
    fresh.load_state_dict(smp.state_dict())
    assert torch.equal(fresh.thickness, smp.thickness) and not fresh.occupied.all()
    rays = camera_rays(6)
    a, b = smp.sample(rays, training=False), fresh.sample(rays, training=False)
    assert torch.equal(a.positions, b.positions) and torch.equal(a.ray_indices, b.ray_indices)


def test_occupancy_cone_angle_grows_steps_with_distance_and_stays_contiguous():
    smp = sampler("occupancy", resolution=16, num_steps=256, cone_angle=0.1)
    t = torch.linspace(0.0, 50.0, 1001, dtype=torch.float64)
    torch.testing.assert_close(smp._t_of_s(smp._s_of_t(t)), t, atol=1e-9, rtol=1e-9)
    o = torch.tensor([[0.0, 0.0, -1.0]])
    rays = Rays(o, torch.tensor([[0.0, 0.0, 1.0]]), torch.tensor([0.0]), torch.tensor([10.0]))
    s = smp.sample(rays, training=False)
    check_packing(s, rays)
    lengths, mid = s.t_ends - s.t_starts, 0.5 * (s.t_starts + s.t_ends)
    expected = (mid * 0.1).clamp(smp.step_size, smp.max_step)
    inner = slice(1, -1)  # the two clipped end steps are shorter
    torch.testing.assert_close(lengths[inner], expected[inner], rtol=0.05, atol=1e-6)
    assert lengths[1] == pytest.approx(smp.step_size, rel=1e-3)  # fixed steps near the origin,
    assert lengths[-2] == pytest.approx(smp.max_step, rel=1e-3)  # at most one cell far away


def test_occupancy_exports_points_and_mesh(tmp_path, grid):
    trimesh = pytest.importorskip("trimesh")
    smp = grid
    cloud = smp.export_points(tmp_path / "grid.ply")
    assert len(cloud.vertices) == int(smp.occupied.sum())
    assert len(trimesh.load(tmp_path / "grid.ply").vertices) == len(cloud.vertices)
    mesh = smp.export_mesh(tmp_path / "grid_mesh.ply")
    centers = smp.occupied_cell_centers().numpy()
    half_cell = 1.0 / 32
    assert abs(mesh.bounds - [centers.min(0) - half_cell, centers.max(0) + half_cell]).max() < 1e-6
    assert sorted(p.name for p in tmp_path.iterdir()) == ["grid.ply", "grid_mesh.ply"]


def test_occupancy_rejects_a_bad_density_fn_and_bad_config():
    smp = sampler("occupancy", resolution=4)
    with pytest.raises(InputError, match="density_fn"):
        smp.update(0, lambda x: torch.zeros(len(x), 1))
    with pytest.raises(ConfigError, match="decay"):
        sampler("occupancy", decay=1.5)
    with pytest.raises(ConfigError, match="num_samples"):
        sampler("uniform", num_samples=0)


# ------------------------------------------- early termination hands its geometry to shading

@pytest.fixture(scope="module")
def tiny_avatar(tmp_path_factory):
    from framework.rendering.avatar import load_avatar
    from tests.tiny_avatar import train_tiny_avatar

    return load_avatar(train_tiny_avatar(tmp_path_factory.mktemp("tiny")), "cpu")


def test_shading_reuses_the_early_termination_geometry(tiny_avatar):
    from framework.core.config import InferenceConfig

    graph = tiny_avatar.graph
    # the graph's torch path (kernels=warp marches a nerf in rounds, without this query)
    renderer = tiny_avatar.renderer(InferenceConfig(warp_grid=False, kernels="torch"))
    val = tiny_avatar.training_dataset().tensors("val")
    code = tiny_avatar.normalise(val["expressions"][0])
    encoded = []
    hook = graph.field.pos_encoder.register_forward_hook(
        lambda _m, args, _out: encoded.append(args[0].shape[0]))

    def render():
        encoded.clear()
        out = renderer.render_view(val["intrinsics"][0], val["cameras"][0], 24, 24,
                                   renderer.prepare(code))
        return out, sum(encoded)

    try:
        reused, n_reused = render()
        graph._early_stop_query = lambda f: (lambda x: graph.density(x, f.code, f))  # density
        twice, n_twice = render()
    finally:
        del graph._early_stop_query
        hook.remove()
    assert torch.equal(reused["samples_per_ray"], twice["samples_per_ray"])
    for key in ("rgb", "opacity", "depth"):
        assert torch.allclose(reused[key], twice[key], atol=1e-5), key
    kept = int(twice["samples_per_ray"].sum())
    assert kept > 0 and n_twice - n_reused == kept  # every kept sample encoded once, not twice
