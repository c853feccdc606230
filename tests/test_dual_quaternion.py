"""Dual-quaternion maths: round trips against matrices, composition, blending, gradients."""

import math

import pytest
import torch
from kornia.geometry.conversions import (axis_angle_to_quaternion,
                                         axis_angle_to_rotation_matrix)

from framework.core.errors import InputError
from framework.geometry.dual_quaternion import (dq_blend, dq_conjugate, dq_from_matrix,
                                                dq_from_rotation_translation, dq_identity,
                                                dq_mul, dq_normalize, dq_to_matrix,
                                                dq_to_rotation_translation, dq_transform_points,
                                                quat_mul, quat_rotate)


def random_rigid(n, dtype=torch.float64, seed=0):
    """Random rotations (angles up to pi) and translations as 4x4 matrices."""
    g = torch.Generator().manual_seed(seed)
    axis = torch.nn.functional.normalize(torch.randn(n, 3, generator=g, dtype=dtype), dim=-1)
    angle = torch.rand(n, 1, generator=g, dtype=dtype) * math.pi
    m = torch.eye(4, dtype=dtype).repeat(n, 1, 1)
    m[:, :3, :3] = axis_angle_to_rotation_matrix(axis * angle)
    m[:, :3, 3] = torch.randn(n, 3, generator=g, dtype=dtype) * 2
    return m


def apply(m, x):
    return (m[..., :3, :3] @ x[..., None])[..., 0] + m[..., :3, 3]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_matrix_round_trip_and_point_transform(dtype):
    m = random_rigid(256, dtype)
    x = torch.randn(256, 3, dtype=dtype, generator=torch.Generator().manual_seed(1))
    dq = dq_from_matrix(m)
    assert torch.allclose(dq_transform_points(dq, x), apply(m, x), atol=1e-5)
    assert torch.allclose(dq_to_matrix(dq), m, atol=1e-5)
    real, dual = dq[:, :4], dq[:, 4:]
    assert torch.allclose(real.norm(dim=-1), torch.ones(256, dtype=dtype), atol=1e-6)
    assert torch.allclose((real * dual).sum(-1), torch.zeros(256, dtype=dtype), atol=1e-6)


def test_rotation_translation_round_trip():
    m = random_rigid(64)
    dq = dq_from_matrix(m)
    q, t = dq_to_rotation_translation(dq)
    assert torch.allclose(t, m[:, :3, 3], atol=1e-12)
    assert torch.allclose(dq_from_rotation_translation(q, t), dq, atol=1e-12)


def test_180_degree_rotations():
    axes = torch.nn.functional.normalize(torch.tensor(
        [[1.0, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [1, -2, 3]], dtype=torch.float64), dim=-1)
    m = torch.eye(4, dtype=torch.float64).repeat(5, 1, 1)
    m[:, :3, :3] = axis_angle_to_rotation_matrix(axes * math.pi)
    m[:, :3, 3] = torch.tensor([0.5, -1.0, 2.0], dtype=torch.float64)
    dq = dq_from_matrix(m)
    assert torch.allclose(dq[:, 0], torch.zeros(5, dtype=torch.float64), atol=1e-7)  # w = 0
    x = torch.randn(5, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    assert torch.allclose(dq_transform_points(dq, x), apply(m, x), atol=1e-7)
    # the antipodal 180-degree quaternion must not cancel in a blend
    pair = torch.stack((dq, torch.cat((-dq[:, :4], -dq[:, 4:]), -1)), dim=1)
    blended = dq_blend(pair, torch.full((5, 2), 0.5, dtype=torch.float64))
    assert torch.allclose(dq_transform_points(blended, x), apply(m, x), atol=1e-7)


def test_composition_and_inverse():
    a, b = random_rigid(32, seed=3), random_rigid(32, seed=4)
    x = torch.randn(32, 3, dtype=torch.float64)
    ab = dq_mul(dq_from_matrix(a), dq_from_matrix(b))
    assert torch.allclose(dq_transform_points(ab, x), apply(a @ b, x), atol=1e-10)
    dq = dq_from_matrix(a)
    assert torch.allclose(dq_mul(dq, dq_conjugate(dq)), dq_identity(32, like=dq), atol=1e-12)
    assert torch.allclose(dq_transform_points(dq_conjugate(dq), apply(a, x)), x, atol=1e-10)


def test_quat_mul_matches_rotation_composition():
    qa = axis_angle_to_quaternion(torch.tensor([[0.3, -0.2, 1.1]], dtype=torch.float64))
    qb = axis_angle_to_quaternion(torch.tensor([[-1.0, 0.4, 0.2]], dtype=torch.float64))
    v = torch.tensor([[0.7, 0.1, -0.5]], dtype=torch.float64)
    assert torch.allclose(quat_rotate(quat_mul(qa, qb), v), quat_rotate(qa, quat_rotate(qb, v)))


def test_blend_identical_and_antipodal():
    dq = dq_from_matrix(random_rigid(16, seed=5))
    w = torch.rand(16, 2, dtype=torch.float64) + 0.1
    same = torch.stack((dq, dq), 1)
    assert torch.allclose(dq_blend(same, w), dq, atol=1e-12)
    antipodal = torch.stack((dq, -dq), 1)
    assert torch.allclose(dq_blend(antipodal, torch.full((16, 2), 0.5).double()), dq, atol=1e-12)
    w_heavier_first = torch.stack((torch.full((16,), 0.7), torch.full((16,), 0.3)), 1).double()
    assert torch.allclose(dq_blend(antipodal, w_heavier_first), dq, atol=1e-12)
    # and with -q heavier the result is -q: the same transform
    out = dq_blend(antipodal, w_heavier_first.flip(1))
    x = torch.randn(16, 3, dtype=torch.float64)
    assert torch.allclose(dq_transform_points(out, x), dq_transform_points(dq, x), atol=1e-10)


def test_blend_analytic_cases():
    """Equal weights of two rotations about one axis give the half-way rotation; pure
    translations blend linearly."""
    axis = torch.nn.functional.normalize(torch.tensor([1.0, 2.0, -0.5], dtype=torch.float64), dim=0)
    zero = torch.zeros(3, dtype=torch.float64)
    qa, qb, qmid = (axis_angle_to_quaternion(axis * a) for a in (0.2, 1.4, 0.8))
    pair = torch.stack((dq_from_rotation_translation(qa, zero),
                        dq_from_rotation_translation(qb, zero)))[None]
    mid = dq_blend(pair, torch.tensor([[1.0, 1.0]], dtype=torch.float64))[0]
    assert torch.allclose(mid, dq_from_rotation_translation(qmid, zero), atol=1e-12)

    one = torch.tensor([1.0, 0, 0, 0], dtype=torch.float64)
    t = torch.randn(4, 3, dtype=torch.float64)
    w = torch.tensor([0.1, 0.2, 0.3, 0.4], dtype=torch.float64)
    out = dq_blend(dq_from_rotation_translation(one.expand(4, 4), t)[None], w[None])[0]
    assert torch.allclose(dq_to_rotation_translation(out)[1], (w[:, None] * t).sum(0), atol=1e-12)


def test_zero_weights_give_identity_without_nan():
    dq = dq_from_matrix(random_rigid(3, seed=6)).requires_grad_(True)
    w = torch.zeros(2, 3, dtype=torch.float64, requires_grad=True)
    out = dq_blend(dq[None].expand(2, 3, 8), w)
    assert torch.equal(out.detach(), dq_identity(2, like=dq))
    out.sum().backward()
    assert torch.isfinite(dq.grad).all() and torch.isfinite(w.grad).all()


def test_normalize_is_a_projection():
    raw = torch.randn(10, 8, dtype=torch.float64)
    n = dq_normalize(raw)
    assert torch.allclose(n[:, :4].norm(dim=-1), torch.ones(10, dtype=torch.float64))
    assert torch.allclose((n[:, :4] * n[:, 4:]).sum(-1), torch.zeros(10, dtype=torch.float64),
                          atol=1e-12)
    assert torch.allclose(dq_normalize(n), n, atol=1e-12)


def test_blend_gradcheck():
    """float64 finite differences through blend + transform, w.r.t. the node rotations (as
    axis-angle), translations, weights and the point."""

    def fn(axis_angle, t, w, x):
        dq = dq_from_rotation_translation(axis_angle_to_quaternion(axis_angle), t)
        return dq_transform_points(dq_blend(dq, w), x)

    g = torch.Generator().manual_seed(7)
    inputs = (torch.randn(5, 3, 3, generator=g, dtype=torch.float64),
              torch.randn(5, 3, 3, generator=g, dtype=torch.float64),
              torch.rand(5, 3, generator=g, dtype=torch.float64) + 0.1,
              torch.randn(5, 3, generator=g, dtype=torch.float64))
    assert torch.autograd.gradcheck(fn, [i.requires_grad_(True) for i in inputs])


def test_bad_shapes_raise_input_error():
    with pytest.raises(InputError, match="last dimension of 8"):
        dq_transform_points(torch.zeros(4, 7), torch.zeros(4, 3))
    with pytest.raises(InputError, match="points"):
        dq_transform_points(dq_identity(4, like=torch.zeros(1)), torch.zeros(4, 2))
    with pytest.raises(InputError, match="do not match"):
        dq_blend(dq_identity(4, 3, like=torch.zeros(1)), torch.ones(4, 2))
    with pytest.raises(InputError, match=r"\[\.\.\., 4, 4\]"):
        dq_from_matrix(torch.eye(3))
