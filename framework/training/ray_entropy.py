"""The entropy of each ray's weights along it: a penalty that sharpens density.

Per ray with opacity ``O = sum_i w_i``, the weights normalised ``p_i = w_i / O`` have entropy
``H = -sum_i p_i log p_i``: ``log n`` when the weight is smeared over ``n`` samples (a soft,
semi-transparent shell the marcher must wade through), 0 when one sample holds it all (a
sharp surface, where early termination stops a ray after a sample or two). InfoNeRF (Kim et
al. 2022) uses this ray entropy, masked to rays that hit something; so does this one: rays
of opacity below ``min_opacity`` (background) carry no surface to sharpen. O(n) on packed
samples.
"""

from __future__ import annotations

import torch

#: rays below this opacity are left out (their weights normalised would be noise)
MIN_OPACITY = 0.1


def weight_entropy_loss(weights: torch.Tensor, ray_indices: torch.Tensor, n_rays: int,
                        min_opacity: float = MIN_OPACITY) -> torch.Tensor:
    """The sum over rays of opacity ``>= min_opacity`` of their weights' entropy (nats),
    divided by ``n_rays`` (0 for no samples)."""
    if weights.numel() == 0:
        return weights.new_zeros(())
    opacity = weights.new_zeros(n_rays).index_add(0, ray_indices, weights)
    p = weights / opacity[ray_indices].clamp(min=1e-10)
    h = -(p * torch.log(p.clamp(min=1e-10)))
    per_ray = weights.new_zeros(n_rays).index_add(0, ray_indices, h)
    return torch.where(opacity >= min_opacity, per_ray, torch.zeros_like(per_ray)).sum() / \
        max(n_rays, 1)
