"""task=bench, the profiler's accounting, and space carving (on the analytic sphere)."""

import json
import time

import pytest
import torch

from framework.core import registry
from framework.geometry import grid
from framework.geometry.carving import carve
from framework.data.dataset import Dataset
from framework.core.errors import ConfigError
from framework.core.profiling import CATEGORIES, Profiler
from framework.inference.frame_profile import format_table
from tests.conftest import compose
from tests.sphere_dataset import BOX, RADIUS, write_sphere_dataset

TINY = ["encoder=hash", "encoder.num_levels=4", "encoder.log2_table_size=12",
        "encoder.max_resolution=64"]
DQ_OCCUPANCY = ["deformer=dq_grid", "deformer.resolution=4", "sampler=occupancy",
                "sampler.resolution=16", "sampler.num_steps=48"]


@pytest.fixture(scope="module")
def sphere(tmp_path_factory):
    return write_sphere_dataset(tmp_path_factory.mktemp("sphere") / "dataset")


def test_nested_timers_are_exclusive_and_add_up_to_the_frame():
    p = Profiler(enabled=True)
    module = torch.nn.Identity()
    p.time_module(module, "model.encoding")
    before = time.perf_counter()
    with p.frame():
        with p.section("render.raymarching"):
            time.sleep(0.01)
            with p.section("model.field"):  # nested: charged to the field, not the sampler
                time.sleep(0.01)
                module(torch.zeros(1))
    wall_ms = 1000 * (time.perf_counter() - before)
    frame = p.frames[-1]
    assert 20.0 <= frame["total"] <= wall_ms  # the frame's timer lies inside the wall clock
    assert frame["render.raymarching"] >= 10.0 and frame["model.canonical"] >= 10.0
    parts = sum(v for k, v in frame.items() if k != "total")
    assert parts == pytest.approx(frame["total"], rel=1e-9)
    assert set(CATEGORIES) <= set(frame) and p.frame_calls[-1] == 3


def test_disabled_profiler_records_nothing_and_bare_restores_hooks():
    p = Profiler(enabled=False)
    module = torch.nn.Linear(2, 2)
    p.time_module(module, "model.encoding")
    with p.frame():
        module(torch.zeros(1, 2))
    assert p.frames == [] and p.section("x") is p.section("y")  # one shared no-op context
    assert len(module._forward_hooks) == 1
    with p.bare():
        assert len(module._forward_hooks) == 0 and len(module._forward_pre_hooks) == 0
    assert len(module._forward_hooks) == 1
    p.enabled = True
    with p.frame():
        module(torch.zeros(1, 2))
    assert p.frame_calls == [1]  # the restored hook times the module again


def test_carving_keeps_the_sphere_and_removes_what_no_silhouette_covers(sphere):
    data = Dataset.load(sphere)
    hull = carve(data, 24)
    x = grid.cell_points(torch.arange(24 ** 3), torch.as_tensor(BOX, dtype=torch.float64), 24)
    inside = x.norm(dim=1) < RADIUS
    assert hull.reshape(-1)[inside].all()  # conservative: never carves the object
    sphere_share = float(inside.double().mean())
    assert sphere_share < float(hull.double().mean()) < 0.6
    # beside the sphere, level with it: outside every silhouette of the arc
    side = (x[:, 0].abs() > 0.13) & (x[:, 1].abs() < 0.02) & (x[:, 2].abs() < 0.02)
    assert not hull.reshape(-1)[side].any()


def test_carving_from_all_around_is_tighter(tmp_path):
    arc = carve(Dataset.load(write_sphere_dataset(tmp_path / "arc", frames=8)), 16)
    ring = carve(Dataset.load(write_sphere_dataset(tmp_path / "ring", frames=8,
                                                   arc_degrees=360)), 16)
    x = grid.cell_points(torch.arange(16 ** 3), torch.as_tensor(BOX, dtype=torch.float64), 16)
    assert ring.reshape(-1)[x.norm(dim=1) < RADIUS].all() and ring.sum() < arc.sum()


def test_carving_rejects_bad_settings(sphere):
    with pytest.raises(ConfigError, match="tolerance"):
        carve(Dataset.load(sphere), 8, tolerance=1.0)


def _bench(overrides, tmp_path):
    cfg = compose(["task=bench", *TINY, *overrides])
    return registry.build("task", cfg.task).run(cfg, tmp_path)


def test_bench_on_an_untrained_graph_over_a_dataset(sphere, tmp_path):
    metrics = _bench([*DQ_OCCUPANCY, f"bench.dataset={sphere}", "bench.frames=2", "bench.warmup=0",
                      "bench.overhead_rounds=1", "bench.pose=true"], tmp_path)
    shares = [metrics[f"bench.{c}.share"] for c in (*CATEGORIES, "pose")]
    assert sum(shares) == pytest.approx(1.0, rel=1e-9)
    assert metrics["bench.pose.ms"] > 0 and metrics["bench.model.encoding.ms"] > 0
    assert 0 < metrics["samples_per_ray"] and metrics["rays_per_s"] > 0
    assert 0 < metrics["psnr_val"] < 60  # untrained, but compared with the true held-out view
    assert 0 <= metrics["overhead_off_bound_pct"] < 2.0
    saved = json.loads((tmp_path / "bench.json").read_text())
    assert saved["ms_per_frame"] == metrics["ms_per_frame"] and "carved" in saved["description"]


def test_bench_without_a_dataset_renders_seats_at_the_given_size(tmp_path):
    metrics = _bench(["deformer=none", "sampler=uniform", "sampler.num_samples=8",
                      "bench.size=8", "bench.frames=5", "bench.overhead_rounds=0"], tmp_path)
    assert metrics["image_size"] == 8 and metrics["frames"] == 5
    assert "psnr_val" not in metrics and "overhead_off_pct" not in metrics
    assert metrics["bench.model.deformation.ms"] == 0.0  # a rigid graph never calls it


def test_bench_config_errors_name_the_field(tmp_path):
    with pytest.raises(ConfigError, match="bench.frames"):
        _bench(["bench.frames=0"], tmp_path)


def test_table_has_a_column_per_configuration():
    a = {f"bench.{c}.{s}": 1.0 for c in CATEGORIES for s in ("ms", "std_ms", "share")}
    b = dict(a, **{"ms_per_frame": 3.0, "ms_per_frame_std": 0.5, "bench.pose.ms": 2.0,
                   "bench.pose.std_ms": 0.1, "bench.pose.share": 0.4})
    table = format_table({"hash": a, "fourier": b}).splitlines()
    assert table[0] == "| category | hash | fourier |"
    assert any(line.startswith("| pose | – | 2.0 ± 0.1 (40%)") for line in table)
    assert any("**3.0 ± 0.5**" in line for line in table)
