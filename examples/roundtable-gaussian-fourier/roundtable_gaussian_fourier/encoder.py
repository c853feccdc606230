"""Gaussian random Fourier features: gamma(x) = [sin(2 pi B x), cos(2 pi B x)], B ~ N(0, sigma^2).

Unlike the axis-aligned log-spaced frequencies of NeRF's positional encoding, random directions
cover all orientations evenly; ``sigma`` sets the bandwidth (Tancik et al. 2020).
"""

import math
from dataclasses import dataclass

import torch

from framework.core.contracts import Encoder
from framework.core.errors import ConfigError
from framework.core.registry import ComponentConfig, register


@register("encoder", "gaussian_fourier")
class GaussianFourierEncoder(Encoder):
    """Random Fourier features with a fixed, seeded Gaussian frequency matrix."""

    @dataclass
    class Config(ComponentConfig):
        num_features: int = 64
        sigma: float = 10.0
        seed: int = 0
        include_input: bool = True

        def __post_init__(self):
            if self.num_features < 1:
                raise ConfigError(f"encoder.num_features must be >= 1, got {self.num_features}")
            if self.sigma <= 0:
                raise ConfigError(f"encoder.sigma must be > 0, got {self.sigma}")

    def __init__(self, cfg: Config, in_dim: int):
        super().__init__()
        generator = torch.Generator().manual_seed(cfg.seed)
        self.register_buffer("frequencies",
                             torch.randn(in_dim, cfg.num_features, generator=generator) * cfg.sigma)
        self.in_dim = in_dim
        self.include_input = cfg.include_input
        self.out_dim = 2 * cfg.num_features + (in_dim if cfg.include_input else 0)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.ndim != 2 or x.shape[1] != self.in_dim:
            raise ValueError(f"gaussian_fourier expects [N, {self.in_dim}], got {list(x.shape)}")
        phase = 2 * math.pi * x @ self.frequencies.to(x.dtype)
        parts = [x] if self.include_input else []
        return torch.cat(parts + [torch.sin(phase), torch.cos(phase)], dim=-1)
