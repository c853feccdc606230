"""Rigid (and similarity) transforms as 4x4 matrices, and their least-squares fit (Kabsch/Umeyama).

kornia has rotation conversions but no Procrustes solver, and the pose correction needs one
that is batched, weighted, keeps ``det R = +1`` when the best orthogonal fit is a reflection, and
refuses point sets that do not determine a rotation (fewer than 3 points, collinear points)
instead of returning an arbitrary one. Functions take numpy or torch and return the same kind.
"""

from __future__ import annotations

from typing import Tuple

import numpy as np
import torch

from framework.core.errors import InputError
from framework.geometry.arrays import check_shape, same_kind, tensor

#: a point set whose second singular value is below this share of its first is collinear.
COLLINEAR_TOL = 1e-6


def make_rigid(R, t):
    """4x4 from rotation ``R [...,3,3]`` and translation ``t [...,3]``."""
    Rt = tensor(R)
    tt = tensor(t, Rt)
    T = torch.zeros(Rt.shape[:-2] + (4, 4), dtype=Rt.dtype, device=Rt.device)
    T[..., :3, :3] = Rt
    T[..., :3, 3] = tt
    T[..., 3, 3] = 1.0
    return same_kind(T, R)


def invert_rigid(T):
    """Inverse of a rigid 4x4 ``[R t; 0 1]`` (exact: ``[R^T, -R^T t]``, no general inverse)."""
    Tt = tensor(T)
    check_shape("T", Tt, (4, 4))
    Rt = Tt[..., :3, :3].transpose(-1, -2)
    out = torch.zeros_like(Tt)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -(Rt @ Tt[..., :3, 3:]).squeeze(-1)
    out[..., 3, 3] = 1.0
    return same_kind(out, T)


def transform_points(T, points):
    """Apply a 4x4 ``T [...,4,4]`` to ``points [...,N,3]``."""
    P = tensor(points)
    Tt = tensor(T, P)
    check_shape("points", P, (3,))
    check_shape("T", Tt, (4, 4))
    out = P @ Tt[..., :3, :3].transpose(-1, -2) + Tt[..., None, :3, 3]
    return same_kind(out, points)


def rotation_angle_deg(R_a, R_b):
    """Geodesic angle between rotations (degrees): the angle of ``R_a^T R_b``."""
    A = tensor(R_a)
    B = tensor(R_b, A)
    rel = A[..., :3, :3].transpose(-1, -2) @ B[..., :3, :3]
    cos = ((rel.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) / 2.0).clamp(-1.0, 1.0)
    return same_kind(torch.rad2deg(torch.arccos(cos)), R_a)


def is_rigid(T, tol: float = 1e-5) -> bool:
    """True when ``T`` is a proper rigid 4x4: orthonormal rotation, ``det = +1``, last row 0001."""
    Tt = tensor(T).to(torch.float64)
    if Tt.shape[-2:] != (4, 4) or not torch.isfinite(Tt).all():
        return False
    R = Tt[..., :3, :3]
    eye = torch.eye(3, dtype=Tt.dtype)
    bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=Tt.dtype)
    return bool(((R.transpose(-1, -2) @ R - eye).abs().max() < tol)
                and ((torch.linalg.det(R) - 1.0).abs().max() < tol)
                and ((Tt[..., 3, :] - bottom).abs().max() < tol))


def _check_spread(name: str, centred: torch.Tensor, weights: torch.Tensor) -> None:
    s = torch.linalg.svdvals(centred * weights.sqrt().unsqueeze(-1))
    bad = (s[..., 1] <= COLLINEAR_TOL * s[..., 0]) | (s[..., 0] <= 1e-12)
    if bad.any():
        which = torch.nonzero(bad.reshape(-1)).reshape(-1)[:5].tolist()
        raise InputError(f"kabsch: the {name} points are collinear or coincide (set(s) {which} "
                         "of the batch): a rotation is not determined")


def kabsch(source, target, weights=None, scale: bool = False) -> Tuple["np.ndarray | torch.Tensor",
                                                                       "np.ndarray | torch.Tensor"]:
    """Best transform ``target ~= s R source + t`` in the (weighted) least-squares sense.

    ``source, target [..., N, 3]`` (batched over leading dims), ``weights [..., N] >= 0``.
    ``scale=False`` is Kabsch (``s = 1``), ``scale=True`` Umeyama's similarity. ``R`` is always a
    proper rotation: when the best orthogonal map is a reflection, the smallest singular direction
    is flipped (Umeyama 1991). Returns ``(T [..., 4, 4], rms [...])`` where ``T`` holds ``s R``
    and ``rms`` is the weighted RMS residual. Fewer than 3 points or collinear sets raise
    :class:`InputError`.

    The fit runs in float64 whatever the input dtype (results come back in it): in float32 the
    covariance of a near-collinear set loses its small singular directions to rounding, and the
    SVD returns rotations tens of degrees off with a small residual and no error.
    """
    given = tensor(source)
    src = given.to(torch.float64)
    dst = tensor(target, src)
    check_shape("source", src, (3,))
    check_shape("target", dst, (3,))
    if src.shape != dst.shape:
        raise InputError(f"kabsch: source {list(src.shape)} and target {list(dst.shape)} "
                         "must have the same shape")
    n = src.shape[-2]
    if n < 3:
        raise InputError(f"kabsch: {n} point pair(s); a rigid fit needs at least 3 "
                         "non-collinear points")
    if weights is None:
        w = torch.ones(src.shape[:-1], dtype=src.dtype, device=src.device)
    else:
        w = tensor(weights, src)
        if w.shape != src.shape[:-1] or not torch.isfinite(w).all() or (w < 0).any():
            raise InputError(f"kabsch: weights must be finite, >= 0 and of shape "
                             f"{list(src.shape[:-1])}, got {list(w.shape)}")
    w = w / w.sum(-1, keepdim=True).clamp_min(1e-300)
    mu_s = (w.unsqueeze(-1) * src).sum(-2)
    mu_d = (w.unsqueeze(-1) * dst).sum(-2)
    cs, cd = src - mu_s.unsqueeze(-2), dst - mu_d.unsqueeze(-2)
    _check_spread("source", cs, w)
    _check_spread("target", cd, w)
    cov = (cd * w.unsqueeze(-1)).transpose(-1, -2) @ cs  # [..., 3, 3] = sum w d s^T
    U, S, Vh = torch.linalg.svd(cov)
    d = torch.sign(torch.linalg.det(U) * torch.linalg.det(Vh))
    d = torch.where(d == 0, torch.ones_like(d), d)
    D = torch.ones(S.shape, dtype=src.dtype, device=src.device)
    D[..., 2] = d
    R = U @ torch.diag_embed(D) @ Vh
    if scale:
        var_s = (w * (cs ** 2).sum(-1)).sum(-1)
        s = (S * D).sum(-1) / var_s
    else:
        s = torch.ones_like(d)
    sR = s[..., None, None] * R
    t = mu_d - (sR @ mu_s.unsqueeze(-1)).squeeze(-1)
    T = make_rigid(sR, t)
    resid = dst - (src @ sR.transpose(-1, -2) + t.unsqueeze(-2))
    rms = (w * (resid ** 2).sum(-1)).sum(-1).sqrt()
    return same_kind(T.to(given.dtype), source), same_kind(rms.to(given.dtype), source)
