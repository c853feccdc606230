"""Kabsch near the collinear limit, on planar sets (a zero singular value) and mirrored sets."""

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from framework.core.errors import InputError
from framework.geometry.rigid import (COLLINEAR_TOL, kabsch, make_rigid, rotation_angle_deg,
                                      transform_points)

RNG = np.random.default_rng(3)


def _line(n, spread):
    t = np.linspace(-1, 1, n)
    pts = np.stack([t, 0.5 * t, -t], 1)
    pts[:, 1] += spread * RNG.normal(size=n)
    return pts


def test_just_above_the_collinear_limit_still_fits_exactly():
    src = _line(10, 1e3 * COLLINEAR_TOL)
    T = make_rigid(Rotation.random(random_state=RNG).as_matrix(), [0.3, -0.1, 2.0])
    found, rms = kabsch(src, transform_points(T, src))
    assert np.isfinite(found).all() and rms < 1e-9
    np.testing.assert_allclose(transform_points(found, src), transform_points(T, src), atol=1e-9)
    assert np.linalg.det(found[:3, :3]) == pytest.approx(1.0)


def test_below_the_collinear_limit_is_refused():
    src = _line(10, 1e-3 * COLLINEAR_TOL)
    with pytest.raises(InputError, match="collinear"):
        kabsch(src, src + 1.0)


@pytest.mark.parametrize("mirror", [False, True])
def test_planar_sets_and_their_mirror_images(mirror):
    """A planar set's mirror image through its own plane is itself: the fit must still be the
    proper rotation (the zero singular value makes the SVD's sign arbitrary)."""
    src = np.c_[RNG.normal(size=(12, 2)), np.zeros(12)]
    dst = src * [1.0, 1.0, -1.0] if mirror else src
    T = make_rigid(Rotation.random(random_state=RNG).as_matrix(), [1.0, 2.0, 3.0])
    found, rms = kabsch(src, transform_points(T, dst))
    assert np.linalg.det(found[:3, :3]) == pytest.approx(1.0) and rms < 1e-9
    np.testing.assert_allclose(found, T, atol=1e-9)


def test_far_from_the_origin_in_float64():
    src = RNG.normal(size=(8, 3)) * 0.05 + 1e6  # small head, large coordinates
    T = make_rigid(Rotation.random(random_state=RNG).as_matrix(), [5.0, 0.0, -5.0])
    found, rms = kabsch(src, transform_points(T, src))
    np.testing.assert_allclose(found[:3, :3], T[:3, :3], atol=1e-6)
    assert rms < 1e-6


@pytest.mark.parametrize("kind", ["numpy", "torch"])
def test_float32_near_collinear_sets_fit_as_well_as_float64(kind):
    """Spread 1e-4 along a line, rounded to float32: the float32 covariance's SVD was up to
    170 degrees off (rms 1e-4, no error); the fit in float64 of the same rounded points is not."""
    rng = np.random.default_rng(0)
    worst = 0.0
    for seed in range(8):
        t = np.linspace(-1, 1, 10)
        pts = np.stack([t, 0.5 * t, -t], 1)
        pts[:, 1] += 1e-4 * rng.normal(size=10)
        T = make_rigid(Rotation.random(random_state=seed).as_matrix(), [0.3, -0.1, 2.0])
        src, dst = pts.astype(np.float32), transform_points(T, pts).astype(np.float32)
        if kind == "torch":
            src, dst = torch.from_numpy(src), torch.from_numpy(dst)
        found, _ = kabsch(src, dst)
        assert found.dtype == src.dtype
        worst = max(worst, float(rotation_angle_deg(np.asarray(found, np.float64)[:3, :3],
                                                    T[:3, :3])))
    assert worst < 0.1
