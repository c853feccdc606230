"""Dual quaternions near 180 degrees, antipodal pairs, vanishing blend weights, and zero-norm
outputs of dq_grid's node network: finite, rigid, with finite gradients."""

import math

import pytest
import torch
from kornia.geometry.conversions import axis_angle_to_rotation_matrix

from framework.core import registry
from framework.core.discovery import load_plugins
from framework.geometry.dual_quaternion import (dq_blend, dq_from_matrix, dq_to_matrix,
                                                dq_transform_points)

load_plugins()


@pytest.mark.parametrize("gap", [1e-3, 1e-6, 1e-9])
def test_near_180_degrees_round_trips(gap):
    axis = torch.nn.functional.normalize(torch.tensor([[0.3, -1.0, 0.7]], dtype=torch.float64))
    m = torch.eye(4, dtype=torch.float64)[None].clone()
    m[:, :3, :3] = axis_angle_to_rotation_matrix(axis * (math.pi - gap))
    m[:, :3, 3] = torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64)
    dq = dq_from_matrix(m)
    assert torch.isfinite(dq).all()
    torch.testing.assert_close(dq_to_matrix(dq), m, atol=1e-7, rtol=0)


@pytest.mark.parametrize("w0", [0.5, 0.5 + 1e-9, 0.5 - 1e-9])
def test_antipodal_pairs_with_nearly_equal_weights_do_not_cancel(w0):
    dq = dq_from_matrix(torch.tensor([[[0.0, -1, 0, 0.2], [1, 0, 0, 0], [0, 0, 1, 0],
                                       [0, 0, 0, 1]]], dtype=torch.float64))
    pair = torch.stack([dq, -dq], dim=1)
    w = torch.tensor([[w0, 1.0 - w0]], dtype=torch.float64)
    x = torch.randn(1, 3, dtype=torch.float64)
    torch.testing.assert_close(dq_transform_points(dq_blend(pair, w), x),
                               dq_transform_points(dq, x), atol=1e-10, rtol=0)


@pytest.mark.parametrize("dtype,scale", [(torch.float32, 1e-30), (torch.float32, 1e-6),
                                         (torch.float64, 1e-300)], ids=str)
def test_vanishing_weights_give_a_rigid_transform_and_finite_gradients(dtype, scale):
    m = torch.eye(4, dtype=dtype).repeat(3, 1, 1)
    m[:, :3, 3] = torch.randn(3, 3, dtype=dtype)
    dq = dq_from_matrix(m)[None].requires_grad_(True)
    w = (torch.tensor([[0.2, 0.3, 0.5]], dtype=dtype) * scale).requires_grad_(True)
    out = dq_blend(dq, w)
    assert torch.isfinite(out).all()
    torch.testing.assert_close(out[0, :4].norm(), torch.ones((), dtype=dtype))
    out.square().sum().backward()
    assert torch.isfinite(dq.grad).all() and torch.isfinite(w.grad).all()


@pytest.mark.parametrize("rotation", ["axis_angle", "quaternion"])
def test_zero_norm_node_outputs(rotation):
    """axis_angle: an exactly zero rotation vector (the initial state); quaternion: an output of
    (-1, 0, 0, 0) cancels the identity offset, a zero-norm quaternion."""
    deformer = registry.build("deformer", {"name": "dq_grid", "resolution": 3, "width": 8,
                                           "depth": 1, "rotation": rotation},
                              aabb=[-1, -1, -1, 1, 1, 1], code_dim=2)
    if rotation == "quaternion":
        with torch.no_grad():
            deformer.mlp.out.bias[:4] = torch.tensor([-1.0, 0.0, 0.0, 0.0])
    x = (torch.rand(16, 3) * 2 - 1).requires_grad_(True)
    out, _ = deformer(x, torch.randn(16, 2))
    assert torch.isfinite(out).all()
    out.sum().backward()
    assert torch.isfinite(x.grad).all()
    assert all(torch.isfinite(p.grad).all() for p in deformer.parameters() if p.grad is not None)
