"""Uniform sampler: ``num_samples`` equal intervals over each ray's part inside the scene box.

The interval ``[near, far]`` of each ray is clipped to its intersection with the AABB (rays that
miss get no samples). Each interval's sample point is its midpoint in evaluation (deterministic)
and uniformly jittered inside the interval in training (stratified sampling: an unbiased
estimate of the rendering integral, so the field is not fit to a fixed set of depths).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch

from framework.core.contracts import DensityFn, Rays, Sampler, Samples
from framework.geometry.aabb import check_aabb, clip_rays
from framework.core.registry import ComponentConfig, register
from framework.core.ranges import at_least, check_ranges


@register("sampler", "uniform")
class UniformSampler(Sampler):
    """N equal intervals per ray inside the scene box; stratified jitter in training."""

    @dataclass
    class Config(ComponentConfig):
        #: samples per ray, evenly spaced between its entry to and exit from the box.
        num_samples: int = 64
        #: jitter each sample inside its interval in training (always the midpoint in eval).
        stratified: bool = True

        def __post_init__(self):
            check_ranges("sampler", self, num_samples=at_least(1))

    def __init__(self, cfg: Config, aabb):
        super().__init__()
        self.cfg = cfg
        self.register_buffer("aabb", check_aabb(aabb).float(), persistent=False)

    def sample(self, rays: Rays, training: bool,
               density_fn: Optional[DensityFn] = None) -> Samples:
        rays.check()
        t0, t1, hit = clip_rays(rays, self.aabb)
        ray_ids = torch.nonzero(hit).squeeze(1)
        n = self.cfg.num_samples
        u = torch.arange(n + 1, device=t0.device, dtype=t0.dtype) / n
        t0h, t1h = t0[ray_ids, None], t1[ray_ids, None]
        edges = t0h + (t1h - t0h) * u  # [H, n + 1]
        starts, ends = edges[:, :-1], edges[:, 1:]
        offset = torch.rand_like(starts) if training and self.cfg.stratified else 0.5
        t = starts + (ends - starts) * offset
        positions = rays.origins[ray_ids, None] + rays.directions[ray_ids, None] * t[..., None]
        return Samples(positions=positions.reshape(-1, 3), t_starts=starts.reshape(-1),
                       t_ends=ends.reshape(-1),
                       ray_indices=ray_ids.repeat_interleave(n), n_rays=len(rays))
