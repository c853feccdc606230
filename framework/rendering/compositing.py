"""Packed volume rendering: composite per-sample density and colour into per-ray pixels.

Samples are packed (``Samples``: contiguous per ray, ordered by ``t``, no padding). With the
optical thickness ``tau_i = sigma_i * delta_i``:

    alpha_i = 1 - exp(-tau_i)                      (as ``-expm1(-tau)``: exact for tiny tau)
    T_i     = exp(-sum_{j < i on the same ray} tau_j)   (log space: no product of (1 - alpha))
    w_i     = T_i * alpha_i

The per-ray exclusive sum is one global cumulative sum minus each ray's value at its first
sample. That subtraction cancels catastrophically in float32 on long packs (the global sum grows
with every ray), so it runs in float64, and ``tau`` is capped at ``TAU_MAX`` inside the sum
(``exp(-80)`` is already 0 at float32 weights' scale), which also keeps ``sigma = inf`` finite.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Callable, Dict, Optional, Union

import torch

from framework.core.contracts import Samples, check_tensor
from framework.core.errors import InputError

#: optical thickness beyond which a sample is fully opaque for the transmittance behind it.
TAU_MAX = 80.0
#: the expected-depth denominator's floor (rays that hit nothing report depth 0).
_DEPTH_EPS = 1e-10


def first_sample_index(ray_indices: torch.Tensor) -> torch.Tensor:
    """For each packed sample, the index of its ray's first sample ``[M]``."""
    m = ray_indices.shape[0]
    arange = torch.arange(m, device=ray_indices.device)
    starts = torch.ones(m, dtype=torch.bool, device=ray_indices.device)
    starts[1:] = ray_indices[1:] != ray_indices[:-1]
    return torch.where(starts, arange, torch.zeros_like(arange)).cummax(dim=0).values


def exclusive_cumsum(values: torch.Tensor, ray_indices: torch.Tensor) -> torch.Tensor:
    """Per-ray exclusive prefix sums of packed ``values [M]`` (accumulated in float64)."""
    if values.shape[0] == 0:
        return values.clone()
    v = values.double()
    before = v.cumsum(dim=0) - v  # global exclusive sum
    return (before - before[first_sample_index(ray_indices)]).to(values.dtype)


def optical_thickness(sigma: torch.Tensor, samples: Samples) -> torch.Tensor:
    """``tau_i = sigma_i (t_end_i - t_start_i)`` ``[M]``; a zero-length interval is transparent
    whatever its density (``inf * 0`` would be NaN)."""
    delta = samples.t_ends - samples.t_starts
    return torch.where(delta > 0, sigma * delta, torch.zeros_like(sigma))


def transmittance(tau: torch.Tensor, ray_indices: torch.Tensor,
                  before: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Light reaching the start of each sample: ``exp(-exclusive_cumsum(tau))`` ``[M]``.

    ``before [M]`` adds optical depth already accumulated in front of each sample's ray segment
    (front-to-back marching in rounds, for early ray termination).
    """
    depth = exclusive_cumsum(tau.clamp(max=TAU_MAX), ray_indices)
    return torch.exp(-(depth if before is None else depth + before.to(depth.dtype)))


def _segment_sum(values: torch.Tensor, ray_indices: torch.Tensor, n_rays: int) -> torch.Tensor:
    out = values.new_zeros((n_rays,) + values.shape[1:])
    return out.index_add(0, ray_indices, values)


def composite(sigma: torch.Tensor, rgb: torch.Tensor, samples: Samples,
              background: Union[torch.Tensor, float] = 0.0) -> Dict[str, torch.Tensor]:
    """Volume-render packed samples into ``rgb [R,3]``, ``opacity [R]``, ``depth [R]`` and the
    per-sample ``weights [M]``; rays without samples show ``background`` (a float, ``[3]`` or
    ``[R, 3]``), blended by ``1 - opacity`` everywhere. The reference :data:`Compositor`;
    :func:`fused_composite` is the same as one Warp kernel."""
    m, r = len(samples), samples.n_rays
    check_tensor("composite sigma", sigma, (m,), finite=False)
    check_tensor("composite rgb", rgb, (m, 3))
    if m and torch.isnan(sigma).any():
        raise InputError("composite: sigma contains NaN (the field produced an invalid density)")
    if m and (sigma < 0).any():
        raise InputError("composite: sigma must be >= 0 (apply the field's density activation)")
    if sigma.dtype in (torch.float16, torch.bfloat16):  # too narrow for the sums, the depth
        # quotient and its gradient (t / tiny overflows): composite in float32, return half
        wide = replace(samples, t_starts=samples.t_starts.float(), t_ends=samples.t_ends.float())
        out = composite(sigma.float(), rgb.float(), wide, background)
        return {k: v.to(sigma.dtype) for k, v in out.items()}
    tau = optical_thickness(sigma, samples)
    alpha = -torch.expm1(-tau)
    weights = transmittance(tau, samples.ray_indices) * alpha
    opacity = _segment_sum(weights, samples.ray_indices, r)
    color = _segment_sum(weights[:, None] * rgb, samples.ray_indices, r)
    t_mid = 0.5 * (samples.t_starts + samples.t_ends)
    depth = _segment_sum(weights * t_mid, samples.ray_indices, r) / opacity.clamp(min=_DEPTH_EPS)
    bg = torch.as_tensor(background, dtype=color.dtype, device=color.device)
    if bg.ndim and bg.shape not in ((3,), (r, 3)):
        raise InputError(f"composite background: expected a float, [3] or [{r}, 3]; "
                         f"got {list(bg.shape)}")
    color = color + (1.0 - opacity)[:, None] * bg
    return {"rgb": color, "opacity": opacity, "depth": depth, "weights": weights}


#: ``(sigma [M], rgb [M, 3], samples, background) -> {rgb, opacity, depth, weights}``
Compositor = Callable[..., Dict[str, torch.Tensor]]


def fused_composite(sigma: torch.Tensor, rgb: torch.Tensor, samples: Samples,
                    background: Union[torch.Tensor, float] = 0.0) -> Dict[str, torch.Tensor]:
    """:func:`composite` (forward and backward) as one Warp thread per ray
    (framework/kernels/composite_warp.py)."""
    from framework.kernels.composite_warp import composite_warp as fused

    return fused(sigma, rgb, samples.t_starts, samples.t_ends, samples.ray_indices,
                 samples.n_rays, background)


#: the compositor each ``kernels`` value (``train.kernels``, ``inference.kernels``) names
COMPOSITORS: Dict[str, Compositor] = {"torch": composite, "warp": fused_composite}
