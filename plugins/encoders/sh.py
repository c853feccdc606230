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
from framework.geometry.spherical_harmonics import MAX_DEGREE, real_sh

@register("encoder", "sh")
class SphericalHarmonicsEncoder(Encoder):
    """Real spherical harmonics of a direction, bands l < degree (degree^2 outputs)."""

    @dataclass
    class Config(ComponentConfig):
        #: bands l < degree: degree^2 features (1-4).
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
