"""Unit dual quaternions for rigid transforms, and their blending (DQB, Kavan et al. 2008).

A dual quaternion is one ``[..., 8]`` tensor: the real part ``[..., :4]`` is the rotation (a unit
quaternion, ``wxyz`` like kornia) and the dual part ``[..., 4:]`` is ``0.5 * t * real`` for the
translation ``t``. Blending rigid transforms this way (weighted sum, then normalise) stays rigid
and, unlike blending matrices, does not collapse volume ("candy-wrapper"). Quaternion <-> matrix
conversion is kornia's; the few products kornia has no functional form for are written here.
Every function broadcasts over leading dimensions and keeps the inputs' device and dtype.
"""

from __future__ import annotations

from typing import Tuple

import torch

from framework.core.errors import InputError


def _check_last(name: str, value: torch.Tensor, size: int) -> None:
    if value.shape[-1:] != (size,):
        raise InputError(f"{name} must have a last dimension of {size}, got shape "
                         f"{tuple(value.shape)}")


def quat_mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product ``a * b`` of ``wxyz`` quaternions ``[..., 4]``."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack((aw * bw - ax * bx - ay * by - az * bz,
                        aw * bx + ax * bw + ay * bz - az * by,
                        aw * by - ax * bz + ay * bw + az * bx,
                        aw * bz + ax * by - ay * bx + az * bw), dim=-1)


def quat_conjugate(q: torch.Tensor) -> torch.Tensor:
    """``(w, -x, -y, -z)``: the inverse rotation of a unit quaternion."""
    return q * q.new_tensor((1.0, -1.0, -1.0, -1.0))


def quat_rotate(q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Rotate vectors ``v [..., 3]`` by unit quaternions ``q [..., 4]`` (two cross products,
    cheaper than building a matrix per point)."""
    u, v = torch.broadcast_tensors(q[..., 1:], v)
    uv = torch.cross(u, v, dim=-1)
    return v + 2.0 * (q[..., :1] * uv + torch.cross(u, uv, dim=-1))


def dq_identity(*shape: int, like: torch.Tensor) -> torch.Tensor:
    """The identity transform ``(1, 0, 0, 0 | 0, 0, 0, 0)`` of shape ``[*shape, 8]``."""
    out = like.new_zeros(*shape, 8)
    out[..., 0] = 1.0
    return out


def dq_mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Composition ``a * b`` (apply ``b`` first): ``(ar br, ar bd + ad br)``."""
    ar, ad = a[..., :4], a[..., 4:]
    br, bd = b[..., :4], b[..., 4:]
    return torch.cat((quat_mul(ar, br), quat_mul(ar, bd) + quat_mul(ad, br)), dim=-1)


def dq_conjugate(dq: torch.Tensor) -> torch.Tensor:
    """Quaternion conjugate of both parts: the inverse of a unit dual quaternion."""
    return torch.cat((quat_conjugate(dq[..., :4]), quat_conjugate(dq[..., 4:])), dim=-1)


def dq_normalize(dq: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """Nearest unit dual quaternion: real part to unit length, dual part made orthogonal to it.

    Divides by the dual norm ``|r| + eps(r.d)/|r|`` (Kavan et al.), so ``r . d = 0`` afterwards and
    the result is an exact rigid transform even after a weighted sum broke the constraint.
    """
    real, dual = dq[..., :4], dq[..., 4:]
    norm = real.norm(dim=-1, keepdim=True).clamp_min(eps)
    real = real / norm
    dual = dual / norm
    dual = dual - real * (real * dual).sum(-1, keepdim=True)
    return torch.cat((real, dual), dim=-1)


def dq_from_rotation_translation(q: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Unit dual quaternion of ``x -> R(q) x + t`` from a unit quaternion ``[..., 4]`` (wxyz)
    and a translation ``[..., 3]``."""
    _check_last("quaternion", q, 4)
    _check_last("translation", t, 3)
    q, t = torch.broadcast_tensors(q, torch.cat((torch.zeros_like(t[..., :1]), t), -1))
    return torch.cat((q, 0.5 * quat_mul(t, q)), dim=-1)


def dq_to_rotation_translation(dq: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """Inverse of :func:`dq_from_rotation_translation`: ``(q [..., 4], t [..., 3])``."""
    _check_last("dual quaternion", dq, 8)
    real = dq[..., :4]
    t = 2.0 * quat_mul(dq[..., 4:], quat_conjugate(real))
    return real, t[..., 1:]


def dq_from_matrix(matrix: torch.Tensor) -> torch.Tensor:
    """Unit dual quaternion of a rigid ``[..., 4, 4]`` (or ``[..., 3, 4]``) matrix."""
    from kornia.geometry.conversions import rotation_matrix_to_quaternion

    if matrix.shape[-2:] not in ((4, 4), (3, 4)):
        raise InputError(f"a rigid transform matrix must be [..., 4, 4] or [..., 3, 4], got "
                         f"shape {tuple(matrix.shape)}")
    q = rotation_matrix_to_quaternion(matrix[..., :3, :3].contiguous())
    return dq_from_rotation_translation(q, matrix[..., :3, 3])


def dq_to_matrix(dq: torch.Tensor) -> torch.Tensor:
    """``[..., 4, 4]`` rigid matrix of a unit dual quaternion."""
    from kornia.geometry.conversions import quaternion_to_rotation_matrix

    q, t = dq_to_rotation_translation(dq)
    out = dq.new_zeros(*dq.shape[:-1], 4, 4)
    out[..., :3, :3] = quaternion_to_rotation_matrix(q)
    out[..., :3, 3] = t
    out[..., 3, 3] = 1.0
    return out


def dq_transform_points(dq: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Apply unit dual quaternions ``[..., 8]`` to points ``[..., 3]`` (broadcasting)."""
    _check_last("points", x, 3)
    q, t = dq_to_rotation_translation(dq)
    return quat_rotate(q, x) + t


def dq_blend(dq: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Dual-quaternion linear blending of ``dq [..., K, 8]`` with weights ``[..., K] >= 0``.

    ``q`` and ``-q`` are the same rotation but cancel in a sum, so every real part is first flipped
    into the hemisphere of the heaviest one (the pivot); with non-negative weights the sum's real
    part then has norm >= the pivot's weight, so normalising never divides by ~0. Rows whose total
    weight is below the dtype's epsilon (no influence at all) get the identity, not 0/0.
    """
    _check_last("dual quaternions", dq, 8)
    if weights.shape != dq.shape[:-1]:
        raise InputError(f"blend weights {tuple(weights.shape)} do not match dual quaternions "
                         f"{tuple(dq.shape)}: expected {tuple(dq.shape[:-1])}")
    real = dq[..., :4].detach()  # the signs are piecewise constant: no gradient through them
    pivot = weights.argmax(dim=-1)[..., None, None]  # [..., 1, 1]
    pivot_real = torch.gather(real, -2, pivot.expand(*pivot.shape[:-1], 4))  # [..., 1, 4]
    signed = weights.copysign((real @ pivot_real.transpose(-1, -2))[..., 0])  # [..., K]
    if torch.is_grad_enabled() and (dq.requires_grad or weights.requires_grad):
        blended = (signed[..., None] * dq).sum(dim=-2)  # its backward is ~2x faster on CPU
    else:
        blended = torch.einsum("...k,...kc->...c", signed, dq)  # its forward is ~2x faster
    empty = weights.sum(dim=-1, keepdim=True) <= torch.finfo(dq.dtype).eps
    blended = torch.where(empty, dq_identity(1, like=dq), blended)
    return dq_normalize(blended)
