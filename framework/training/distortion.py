"""mip-NeRF 360's distortion loss on packed samples, in its O(n) form.

Per ray, with weights ``w_i`` on intervals ``[s_i, e_i]`` of midpoint ``m_i``:

    L = sum_{i,j} w_i w_j |m_i - m_j|  +  1/3 sum_i w_i^2 (e_i - s_i)

small when a ray's weight sits in one short interval (a sharp surface), large for density
smeared along the ray or split between a surface and a floater. The double sum is
``2 sum_i w_i (m_i W_i - S_i)`` with the exclusive prefix sums ``W_i = sum_{j<i} w_j`` and
``S_i = sum_{j<i} w_j m_j`` (samples are packed in ``t`` order per ray), so it costs O(n), not
O(n^2) (Barron et al. 2022, eq. 15; nerfacc and torch_efficient_distloss use the same
identity). The prefix sums are the compositor's float64 ones.
"""

from __future__ import annotations

import torch

from framework.rendering.compositing import exclusive_cumsum


def distortion_loss(weights: torch.Tensor, t_starts: torch.Tensor, t_ends: torch.Tensor,
                    ray_indices: torch.Tensor, n_rays: int) -> torch.Tensor:
    """The mean over ``n_rays`` rays of their distortion (0 for rays without samples)."""
    if weights.numel() == 0:
        return weights.new_zeros(())
    mid = 0.5 * (t_starts + t_ends)
    before_w = exclusive_cumsum(weights, ray_indices)
    before_wm = exclusive_cumsum(weights * mid, ray_indices)
    inter = 2.0 * weights * (mid * before_w - before_wm)
    intra = weights ** 2 * (t_ends - t_starts) / 3.0
    return (inter + intra).sum() / max(n_rays, 1)
