"""Orthonormal real spherical harmonics up to degree 4 (bands l < 4): the direction encoding
of the ``sh`` encoder (plugins/encoders/sh.py) and the function the web page evaluates for a
baked avatar's colour head (framework/inference/web/page/avatar.js ``encodeDir``), so the
export can check an encoder against it instead of trusting its name."""

from __future__ import annotations

import torch

MAX_DEGREE = 4


def real_sh(d: torch.Tensor, degree: int) -> torch.Tensor:
    """Orthonormal real spherical harmonics ``[N, degree^2]`` of unit vectors ``d [N, 3]``."""
    x, y, z = d.unbind(-1)
    out = [torch.full_like(x, 0.28209479177387814)]
    if degree > 1:
        out += [-0.48860251190291987 * y, 0.48860251190291987 * z, -0.48860251190291987 * x]
    if degree > 2:
        x2, y2, z2 = x * x, y * y, z * z
        out += [1.0925484305920792 * x * y, -1.0925484305920792 * y * z,
                0.94617469575755997 * z2 - 0.31539156525251999, -1.0925484305920792 * x * z,
                0.54627421529603959 * (x2 - y2)]
    if degree > 3:
        out += [0.59004358992664352 * y * (y2 - 3.0 * x2), 2.8906114426405538 * x * y * z,
                0.45704579946446572 * y * (1.0 - 5.0 * z2),
                0.3731763325901154 * z * (5.0 * z2 - 3.0),
                0.45704579946446572 * x * (1.0 - 5.0 * z2), 1.4453057213202769 * z * (x2 - y2),
                0.59004358992664352 * x * (3.0 * y2 - x2)]
    return torch.stack(out, dim=-1)
