"""One-blob encoding (Mueller et al., Neural Importance Sampling, 2019) of bounded scalars.

Each scalar ``u`` (rescaled from ``[low, high]`` to ``[0, 1]``) becomes ``k`` bins holding the
mass of a Gaussian ``N(u, sigma^2)`` over each bin ``[i/k, (i+1)/k]``: a soft one-hot that keeps
nearby values close and is smooth in ``u`` (differentiable, unlike a hard one-hot). Computed
with the normal CDF, so it is exact rather than a sampled kernel.

Boundaries (``boundary``):
- ``clamp``: inputs are clamped to the range and the two end bins extend to +-infinity, so the
  mass that falls outside the range stays in the end bins: every encoding sums to exactly 1,
  also for inputs on the range ends.
- ``wrap``: the range is periodic (phase, time of a loop); the Gaussian is wrapped around the
  circle (summed over enough shifted copies that the rest is below 1e-15), so ``low`` and
  ``high`` encode identically.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from framework.core.contracts import Encoder
from framework.core.registry import ComponentConfig, register
from framework.core.ranges import Rule, at_least, check_ranges, one_of

_BOUNDARIES = ("clamp", "wrap")


@register("encoder", "oneblob")
class OneBlobEncoder(Encoder):
    """Soft one-hot: a Gaussian's mass over k bins per scalar (clamped or periodic range)."""

    @dataclass
    class Config(ComponentConfig):
        #: kernels across [low, high] per input axis (the features per axis).
        bins: int = 16
        #: kernel width as a fraction of the range; 0 means Mueller et al.'s 1 / bins.
        sigma: float = 0.0
        #: the input range the bins cover: its lower end ...
        low: float = 0.0
        #: ... and its upper end (> low).
        high: float = 1.0
        #: inputs outside [low, high]: "clamp" onto the range, or "wrap" around it (periodic).
        boundary: str = "clamp"

        def __post_init__(self):
            check_ranges("encoder", self, bins=at_least(1), sigma=at_least(0),
                         high=Rule(lambda v: v > self.low, f"> low ({self.low})"),
                         boundary=one_of(_BOUNDARIES))

    def __init__(self, cfg: Config, in_dim: int):
        super().__init__()
        self.cfg = cfg
        self.in_dim = in_dim
        self.out_dim = in_dim * cfg.bins
        self.domain = (cfg.low, cfg.high)
        self.sigma = cfg.sigma or 1.0 / cfg.bins
        # Summing copies shifted by -m..m misses at most 2 ndtr(-m / sigma) of the mass:
        # below 1e-16 once m >= 8.5 sigma.
        self.copies = math.ceil(8.5 * self.sigma) + 1 if cfg.boundary == "wrap" else 0

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        self.check_input(x)
        u = (x - self.cfg.low) / (self.cfg.high - self.cfg.low)
        edges = torch.arange(self.cfg.bins + 1, device=x.device, dtype=x.dtype) / self.cfg.bins
        if self.cfg.boundary == "clamp":
            u = u.clamp(0.0, 1.0)
            edges[0], edges[-1] = -math.inf, math.inf
            cdf = torch.special.ndtr((edges - u[..., None]) / self.sigma)  # [N, D, k+1]
        else:
            u = torch.remainder(u, 1.0)
            shifts = torch.arange(-self.copies, self.copies + 1, device=x.device, dtype=x.dtype)
            z = (edges[:, None] - u[..., None, None] - shifts) / self.sigma  # [N, D, k+1, S]
            cdf = torch.special.ndtr(z).sum(dim=-1)
        return (cdf[..., 1:] - cdf[..., :-1]).flatten(1)
