"""Real spherical harmonics of view directions (Instant-NGP's direction encoding).

``degree`` bands ``l < degree`` give ``degree^2`` orthonormal functions on the unit sphere: a
smooth, compact basis for view-dependent colour (16 numbers at degree 4, against 27 for Fourier
features with L = 4). Directions are normalised first, so any non-zero vector is accepted.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from framework.core.contracts import Encoder
from framework.core.errors import ConfigError
from framework.core.registry import ComponentConfig, register
from framework.core.ranges import check_ranges, within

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


@register("encoder", "sh")
class SphericalHarmonicsEncoder(Encoder):
    """Real spherical harmonics of a direction, bands l < degree (degree^2 outputs)."""

    @dataclass
    class Config(ComponentConfig):
        degree: int = 4

        def __post_init__(self):
            check_ranges("encoder", self, degree=within(1, MAX_DEGREE))

    def __init__(self, cfg: Config, in_dim: int):
        super().__init__()
        if in_dim != 3:
            raise ConfigError(f"encoder 'sh' encodes 3-D directions; got in_dim={in_dim}")
        self.in_dim = 3
        self.degree = cfg.degree
        self.out_dim = cfg.degree ** 2

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        self.check_input(x)
        return real_sh(torch.nn.functional.normalize(x, dim=-1), self.degree)
