"""task=analyze on the analytic sphere: exact motion figures, lattice fits, the preset round trip."""

import json

import numpy as np
import pytest
from omegaconf import OmegaConf

from framework.core import registry
from framework.data.dataset import Dataset
from framework.core.errors import ConfigError
from framework.data.scene_analysis import (detail_analysis, lattice_resolution, motion_analysis,
                                     recommend)
from plugins.encoders.hash import level_resolutions
from tests.conftest import compose, run_cli
from tests.sphere_dataset import AMPLITUDE_M, BOX, MOVING, codes, write_sphere_dataset


@pytest.fixture(scope="module")
def sphere(tmp_path_factory):
    return write_sphere_dataset(tmp_path_factory.mktemp("sphere") / "dataset", frames=12)


def test_motion_figures_are_exact(sphere):
    data = Dataset.load(sphere)
    out = motion_analysis(data, motion_mm=1.0, code_mm=0.5, max_node_resolution=16)
    train = codes(12)[[i for i in range(12) if i % 4 != 3]]
    c0 = train[:, 0] - train[:, 0].mean()
    assert out["max_motion_mm"] == pytest.approx(1000 * AMPLITUDE_M * np.abs(c0).max(), rel=1e-6)
    assert out["moving_fraction"] == pytest.approx(MOVING / 40)
    assert out["code_effect_mm"][0] == pytest.approx(1000 * AMPLITUDE_M * np.ptp(train[:, 0]),
                                                     rel=1e-6)
    assert out["droppable_code_dims"] == [1, 2] and out["effective_code_dim"] == 1
    assert out["lattice_rms_error_mm"] <= 1.0 and 2 <= out["node_resolution_needed"] <= 16
    lo, hi = np.asarray(out["moving_region_aabb"][:3]), np.asarray(out["moving_region_aabb"][3:])
    assert (lo >= np.asarray(BOX[:3]) - 1e-6).all() and (hi <= np.asarray(BOX[3:]) + 1e-6).all()


def test_lattice_fits_linear_motion_with_two_nodes_and_gives_up_on_a_tear():
    box = np.array(BOX)
    rng = np.random.default_rng(0)
    points = rng.uniform(-0.1, 0.1, (30, 3))
    slope = np.array([[0.0, 0.02, 0.0], [0.01, 0.0, 0.0], [0.0, 0.0, 0.03]])
    shift = np.stack([s * (points @ slope.T + [0.001, 0.0, 0.002]) for s in (1.0, -0.5)])
    resolution, error = lattice_resolution(points, shift, box, 1e-6, 8)
    assert resolution == 2 and error < 1e-6  # trilinear interpolation is exact for affine motion
    torn = rng.uniform(-0.1, 0.1, (200, 3))  # two halves sliding apart: a tear at x = 0
    shift = np.zeros((1, 200, 3))
    shift[0, :, 1] = np.where(torn[:, 0] > 0, 0.01, -0.01)
    resolution, error = lattice_resolution(torn, shift, box, 1.0, 8)
    assert resolution == 9 and error > 1.0


def test_detail_caps_the_hash_levels_at_two_cells_per_pixel(sphere):
    dataset = Dataset.load(sphere)
    f = 0.5 * 16 / np.tan(np.radians(15.0))  # 16 px, 30 deg field of view
    detail = detail_analysis(dataset, level_resolutions(8, 16, 512))
    assert detail["pixels_across_box"] == pytest.approx(f * 0.3 / 0.6, rel=1e-6)  # box / 0.6 m
    assert detail["finest_supervised_resolution"] == 30  # ceil(2 x 14.93)
    # levels 16, 26 | 43, 70, ...: two are supervised, one more resolves the pixel itself
    assert detail["hash_levels_default"][:3] == [16, 26, 43]
    assert detail["hash_levels_recommended"] == [3, 43]
    assert "hash_levels_recommended" not in detail_analysis(dataset, [4, 8, 16])  # fine already


def test_recommendation_branches():
    occ = {"occupied_fraction_hull": 0.9}
    still = {"max_motion_mm": 0.3, "motion_threshold_mm": 1.0, "droppable_code_dims": []}
    rec = recommend(occ, still, occupancy_below=0.8)
    assert (rec.deformer, rec.sampler, rec.node_resolution) == ("none", "uniform", None)
    torn = dict(still, max_motion_mm=9.0, node_resolution_needed=25, max_node_resolution=24,
                lattice_rms_error_mm=3.0)
    rec = recommend({**occ, "occupied_fraction_checkpoint": 0.2}, torn, occupancy_below=0.8)
    assert (rec.deformer, rec.sampler) == ("offset", "occupancy")  # the tighter estimate wins


def test_task_writes_a_preset_that_runs_back(sphere, tmp_path):
    cfg = compose(["task=analyze", f"task.dataset={sphere}", "task.resolution=16"])
    metrics = registry.build("task", cfg.task).run(cfg, tmp_path)
    analysis = json.loads((tmp_path / "analysis.json").read_text())
    assert 0.155 < metrics["occupied_fraction_hull"] < 0.6  # a sphere fills 15.5% of its box
    assert analysis["recommendation"]["sampler"] == "occupancy"
    assert analysis["recommendation"]["deformer"] == "dq_grid"
    preset = OmegaConf.load(tmp_path / "preset" / "recommended.yaml")
    assert preset.deformer.resolution == analysis["motion"]["node_resolution_needed"]
    result = run_cli("--config-dir", str(tmp_path), "preset=recommended", "--cfg", "job",
                     cwd=tmp_path, timeout=120)
    assert result.returncode == 0, result.stderr
    job = OmegaConf.create(result.stdout)
    assert job.deformer.name == "dq_grid" and job.sampler.name == "occupancy"
    assert job.deformer.resolution == preset.deformer.resolution
    region = analysis["motion"]["moving_region_aabb"]
    assert list(job.deformer.region) == pytest.approx(region, abs=1e-4)  # nodes only there
    levels, finest = analysis["detail"]["hash_levels_recommended"]
    assert (job.encoder.name, job.encoder.num_levels, job.encoder.max_resolution) == \
        ("hash", levels, finest)
    assert job.train == compose().train  # the base preset's (balanced: the defaults') budgets


def test_task_errors_name_the_cause(tmp_path):
    cfg = compose(["task=analyze"])
    with pytest.raises(ConfigError, match="task.dataset"):
        registry.build("task", cfg.task).run(cfg, tmp_path)
    with pytest.raises(ConfigError, match="task.tolerance"):
        registry.build("task", compose(["task=analyze", "task.tolerance=1.5"]).task)
