"""Kabsch/Umeyama and rigid-transform helpers."""

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from framework.core.errors import InputError
from framework.geometry.rigid import (invert_rigid, is_rigid, kabsch, make_rigid,
                                      rotation_angle_deg, transform_points)

RNG = np.random.default_rng(1)


def _random_rigid(n=None):
    R = Rotation.random(n, random_state=RNG).as_matrix()
    t = RNG.normal(size=(3,) if n is None else (n, 3))
    return make_rigid(R, t)


def test_kabsch_recovers_a_random_rigid_transform_exactly():
    T = _random_rigid()
    src = RNG.normal(size=(12, 3))
    found, rms = kabsch(src, transform_points(T, src))
    np.testing.assert_allclose(found, T, atol=1e-12)
    assert rms < 1e-12 and isinstance(found, np.ndarray)


def test_kabsch_is_batched():
    T = _random_rigid(5)
    src = RNG.normal(size=(5, 8, 3))
    found, rms = kabsch(torch.tensor(src), torch.tensor(transform_points(T, src)))
    assert found.shape == (5, 4, 4) and rms.shape == (5,)
    np.testing.assert_allclose(found.numpy(), T, atol=1e-12)


def test_umeyama_recovers_the_scale():
    T = _random_rigid()
    src = RNG.normal(size=(10, 3))
    dst = 2.5 * src @ T[:3, :3].T + T[:3, 3]
    found, rms = kabsch(src, dst, scale=True)
    np.testing.assert_allclose(found[:3, :3], 2.5 * T[:3, :3], atol=1e-12)
    np.testing.assert_allclose(found[:3, 3], T[:3, 3], atol=1e-12)
    assert rms < 1e-12


def test_reflection_case_returns_the_best_proper_rotation():
    src = RNG.normal(size=(15, 3))
    mirrored = src * np.array([-1.0, 1.0, 1.0])  # the best orthogonal map is a reflection
    found, rms = kabsch(src, mirrored)
    R = found[:3, :3]
    assert np.linalg.det(R) == pytest.approx(1.0)
    centred_s, centred_d = src - src.mean(0), mirrored - mirrored.mean(0)
    best, _ = Rotation.align_vectors(centred_d, centred_s)  # scipy's own proper-rotation fit
    np.testing.assert_allclose(R, best.as_matrix(), atol=1e-9)
    assert rms > 0.1  # a mirror image cannot be matched by a rotation


def test_zero_weights_ignore_outliers():
    T = _random_rigid()
    src = RNG.normal(size=(10, 3))
    dst = transform_points(T, src)
    dst[:3] += 5.0  # outliers
    weights = np.r_[np.zeros(3), np.ones(7)]
    found, rms = kabsch(src, dst, weights=weights)
    np.testing.assert_allclose(found, T, atol=1e-12)
    assert rms < 1e-12


def test_kabsch_gradient_matches_finite_differences():
    src = torch.tensor(RNG.normal(size=(6, 3)))
    dst = torch.tensor(RNG.normal(size=(6, 3)), requires_grad=True)
    assert torch.autograd.gradcheck(lambda d: kabsch(src, d)[0], (dst,))


@pytest.mark.parametrize("points,match", [
    (np.array([[0.0, 0, 0], [1, 0, 0]]), "at least 3"),
    (np.array([[0.0, 0, 0], [1, 1, 1], [2, 2, 2], [3, 3, 3]]), "collinear"),
    (np.zeros((4, 3)), "collinear"),
])
def test_degenerate_point_sets_are_rejected(points, match):
    with pytest.raises(InputError, match=match):
        kabsch(points, points + 1.0)


def test_mismatched_and_non_finite_inputs_are_rejected():
    with pytest.raises(InputError, match="same shape"):
        kabsch(np.zeros((4, 3)), np.zeros((5, 3)))
    bad = RNG.normal(size=(4, 3))
    bad[0, 0] = np.nan
    with pytest.raises(InputError, match="NaN"):
        kabsch(bad, bad)
    with pytest.raises(InputError, match="weights"):
        kabsch(RNG.normal(size=(4, 3)), RNG.normal(size=(4, 3)), weights=-np.ones(4))


def test_invert_compose_and_angles():
    T = _random_rigid()
    np.testing.assert_allclose(T @ invert_rigid(T), np.eye(4), atol=1e-12)
    assert is_rigid(T) and is_rigid(invert_rigid(T))
    assert not is_rigid(np.diag([1.0, 1.0, -1.0, 1.0]))  # a reflection is not rigid
    R = Rotation.from_rotvec([0.0, 0.0, np.radians(33.0)]).as_matrix()
    assert rotation_angle_deg(np.eye(3), R) == pytest.approx(33.0)
    assert rotation_angle_deg(R, R) == pytest.approx(0.0, abs=1e-5)
