"""The packed compositor (``framework/rendering/compositing.py`` ``composite``) forward and backward as Warp
kernels under a torch autograd Function: one thread per ray, no ``[M]``-sized temporaries.

Semantics are the torch reference's, which stays the fallback: ``tau_i = sigma_i delta_i``
(a zero-length or reversed interval is transparent whatever its density), ``alpha_i = 1 -
exp(-tau_i)`` computed without cancellation for tiny ``tau``, ``T_i = exp(-sum_{j<i}
min(tau_j, TAU_MAX))``, ``w_i = T_i alpha_i``; ``opacity = sum w``, ``rgb = sum w c + (1 -
opacity) background``, ``depth = sum w t_mid / max(opacity, 1e-10)``. The reference needs
float64 for its per-ray sums (a global cumulative sum minus each ray's start cancels); a thread
that walks one ray from its first sample has no such cancellation, so the kernel sums in the
input's precision.

Backward (the standard reverse recurrence, as in nerfacc / instant-ngp): with ``g_i`` the
gradient reaching ``w_i`` (from the weights, the opacity, the colour and the depth sum),
``dL/dtau_k = g_k T_k exp(-tau_k) - [tau_k <= TAU_MAX] sum_{i>k} g_i w_i``, walked from the
ray's last sample to its first so the suffix sum is exact. Gradients flow into ``sigma`` and
``rgb`` (and, in torch, into the background); none into ``t_starts``/``t_ends`` (the samplers'
intervals are not trained): asking for one raises. Background blend and the depth quotient are
torch ops on ``[R]`` outside the Function, so their gradients are torch's own.

Input checks run inside the first kernel (flags, one read back): ray indices in range and
sorted (the samplers' packing; the kernel finds each ray's run from its boundaries), sigma
neither NaN nor negative, rgb finite. float32 and float64; half inputs composite in float32.
"""

from __future__ import annotations

from typing import Any, Dict, Union

import torch
from torch.autograd.function import once_differentiable

from framework.core.errors import InputError
from framework.kernels.warp_runtime import array, warp_device, launch, warp

wp = warp()
wp.set_module_options({"enable_backward": False})  # the backward is written by hand below

#: ``framework.render``'s constants (tests check they agree): the optical thickness beyond
#: which a sample is opaque for what lies behind it, and the depth quotient's floor.
TAU_MAX = 80.0
DEPTH_EPS = 1e-10
_DTYPES = (torch.float32, torch.float64)
#: samples per CPU range of ``_ray_ranges`` (a few ns each: split only very long packs).
_RANGES_GRAIN = 1 << 18
#: what the check flags of ``_ray_ranges`` mean, in the reference's words.
_ERRORS = ("composite: ray_indices must be sorted, each in [0, n_rays) (packed samples)",
           "composite: sigma contains NaN (the field produced an invalid density)",
           "composite: sigma must be >= 0 (apply the field's density activation)",
           "composite rgb contains NaN or inf")


@wp.func
def one_minus_exp(tau: Any):
    """``1 - exp(-tau) = -expm1(-tau)`` (Warp has no expm1): Kahan's ``(u - 1) x / log u`` with
    ``u = exp(x)``, accurate to a few ulps for tiny ``tau``; 1 for ``tau = inf``."""
    u = wp.exp(-tau)
    if u == type(tau)(1.0):
        return tau
    if u == type(tau)(0.0):
        return type(tau)(1.0)
    return (u - type(tau)(1.0)) * tau / wp.log(u)


@wp.func
def thickness(sigma: Any, t0: Any, t1: Any):
    """``sigma (t1 - t0)``, 0 for an empty or reversed interval (``inf * 0`` would be NaN)."""
    delta = t1 - t0
    return wp.where(delta > type(delta)(0.0), sigma * delta, type(delta)(0.0))


@wp.kernel
def _ray_ranges(first: int, ray_indices: wp.array(dtype=wp.int64), n_rays: int,
                sigma: wp.array(dtype=Any), rgb: wp.array2d(dtype=Any),
                starts: wp.array(dtype=int), ends: wp.array(dtype=int),
                bad: wp.array(dtype=int)):
    """One thread per sample: a ray's first sample writes its start, its last one its end (each
    written once: disjoint); checks set flags (equal stores, a benign race)."""
    i = wp.tid() + first
    m = ray_indices.shape[0]
    r = ray_indices[i]
    if r < wp.int64(0) or r >= wp.int64(n_rays):
        bad[0] = 1
        return
    if i == 0:
        starts[int(r)] = i
    elif ray_indices[i - 1] != r:
        starts[int(r)] = i
        if ray_indices[i - 1] > r:
            bad[0] = 1
    if i == m - 1:
        ends[int(r)] = i + 1
    elif ray_indices[i + 1] != r:
        ends[int(r)] = i + 1
    if wp.isnan(sigma[i]):
        bad[1] = 1
    elif sigma[i] < type(sigma[i])(0.0):
        bad[2] = 1
    for c in range(3):
        if not wp.isfinite(rgb[i, c]):
            bad[3] = 1


@wp.kernel
def _composite_forward(first: int, starts: wp.array(dtype=int), ends: wp.array(dtype=int),
                       sigma: wp.array(dtype=Any), rgb: wp.array2d(dtype=Any),
                       t_starts: wp.array(dtype=Any), t_ends: wp.array(dtype=Any),
                       color: wp.array2d(dtype=Any), opacity: wp.array(dtype=Any),
                       depth_sum: wp.array(dtype=Any), weights: wp.array(dtype=Any),
                       trans: wp.array(dtype=Any)):
    r = wp.tid() + first
    zero = type(sigma[0])(0.0)
    tau_max = type(zero)(TAU_MAX)
    half = type(zero)(0.5)
    depth = zero  # optical depth in front of the sample
    acc = zero
    c0 = zero
    c1 = zero
    c2 = zero
    d = zero
    for i in range(starts[r], ends[r]):
        tau = thickness(sigma[i], t_starts[i], t_ends[i])
        t = wp.exp(-depth)
        w = t * one_minus_exp(tau)
        weights[i] = w
        trans[i] = t
        acc += w
        c0 += w * rgb[i, 0]
        c1 += w * rgb[i, 1]
        c2 += w * rgb[i, 2]
        d += w * (half * (t_starts[i] + t_ends[i]))
        depth += wp.min(tau, tau_max)
    color[r, 0] = c0
    color[r, 1] = c1
    color[r, 2] = c2
    opacity[r] = acc
    depth_sum[r] = d


@wp.kernel
def _composite_backward(first: int, starts: wp.array(dtype=int), ends: wp.array(dtype=int),
                        sigma: wp.array(dtype=Any), rgb: wp.array2d(dtype=Any),
                        t_starts: wp.array(dtype=Any), t_ends: wp.array(dtype=Any),
                        weights: wp.array(dtype=Any), trans: wp.array(dtype=Any),
                        g_color: wp.array2d(dtype=Any), g_opacity: wp.array(dtype=Any),
                        g_depth_sum: wp.array(dtype=Any), g_weights: wp.array(dtype=Any),
                        d_sigma: wp.array(dtype=Any), d_rgb: wp.array2d(dtype=Any)):
    """One thread per ray, last sample first; writes only its own samples' gradients."""
    r = wp.tid() + first
    zero = type(sigma[0])(0.0)
    tau_max = type(zero)(TAU_MAX)
    half = type(zero)(0.5)
    gc0 = g_color[r, 0]
    gc1 = g_color[r, 1]
    gc2 = g_color[r, 2]
    behind = zero  # sum over the ray's later samples of g_i w_i
    i = ends[r]
    while i > starts[r]:
        i -= 1
        w = weights[i]
        g = (g_weights[i] + g_opacity[r] + gc0 * rgb[i, 0] + gc1 * rgb[i, 1] + gc2 * rgb[i, 2]
             + g_depth_sum[r] * (half * (t_starts[i] + t_ends[i])))
        d_rgb[i, 0] = w * gc0
        d_rgb[i, 1] = w * gc1
        d_rgb[i, 2] = w * gc2
        tau = thickness(sigma[i], t_starts[i], t_ends[i])
        d_tau = g * trans[i] * wp.exp(-tau) - wp.where(tau <= tau_max, behind, zero)
        delta = t_ends[i] - t_starts[i]
        d_sigma[i] = wp.where(delta > zero, d_tau * delta, zero)
        behind += g * w


for _t in (wp.float32, wp.float64):
    _a1, _a2 = wp.array(dtype=_t), wp.array2d(dtype=_t)
    wp.overload(_ray_ranges, {"sigma": _a1, "rgb": _a2})
    wp.overload(_composite_forward, {"sigma": _a1, "rgb": _a2, "t_starts": _a1, "t_ends": _a1,
                                     "color": _a2, "opacity": _a1, "depth_sum": _a1,
                                     "weights": _a1, "trans": _a1})
    wp.overload(_composite_backward, {"sigma": _a1, "rgb": _a2, "t_starts": _a1, "t_ends": _a1,
                                      "weights": _a1, "trans": _a1, "g_color": _a2,
                                      "g_opacity": _a1, "g_depth_sum": _a1, "g_weights": _a1,
                                      "d_sigma": _a1, "d_rgb": _a2})


class _Composite(torch.autograd.Function):
    """``(sigma, rgb, t_starts, t_ends, ray_indices, n_rays) -> (color [R,3], opacity [R],
    depth_sum [R], weights [M])``, before background and depth quotient."""

    @staticmethod
    def forward(ctx, sigma, rgb, t_starts, t_ends, ray_indices, n_rays: int):
        m, device = sigma.shape[0], warp_device(sigma)
        starts = torch.zeros(n_rays, dtype=torch.int32, device=sigma.device)
        ends = torch.zeros_like(starts)
        color = sigma.new_zeros(n_rays, 3)
        opacity, depth_sum = sigma.new_zeros(n_rays), sigma.new_zeros(n_rays)
        weights, trans = sigma.new_empty(m), sigma.new_empty(m)
        if m:
            bad = torch.zeros(len(_ERRORS), dtype=torch.int32, device=sigma.device)
            launch(_ray_ranges, m, [array(ray_indices), n_rays, array(sigma), array(rgb),
                                    array(starts), array(ends), array(bad)], device,
                   grain=_RANGES_GRAIN)
            for flag, message in zip(bad.tolist(), _ERRORS):
                if flag:
                    raise InputError(message)
            launch(_composite_forward, n_rays,
                   [array(starts), array(ends), array(sigma), array(rgb), array(t_starts),
                    array(t_ends), array(color), array(opacity), array(depth_sum),
                    array(weights), array(trans)], device)
        ctx.save_for_backward(sigma, rgb, t_starts, t_ends, starts, ends, weights, trans)
        return color, opacity, depth_sum, weights

    @staticmethod
    @once_differentiable
    def backward(ctx, g_color, g_opacity, g_depth_sum, g_weights):
        sigma, rgb, t_starts, t_ends, starts, ends, weights, trans = ctx.saved_tensors
        n_rays, m = starts.shape[0], sigma.shape[0]
        d_sigma, d_rgb = torch.zeros_like(sigma), torch.zeros_like(rgb)
        if m:
            def grad(g, *shape):  # an output that got no gradient contributes zeros
                return sigma.new_zeros(shape) if g is None else g.contiguous()
            launch(_composite_backward, n_rays,
                   [array(starts), array(ends), array(sigma), array(rgb), array(t_starts),
                    array(t_ends), array(weights), array(trans),
                    array(grad(g_color, n_rays, 3)), array(grad(g_opacity, n_rays)),
                    array(grad(g_depth_sum, n_rays)), array(grad(g_weights, m)),
                    array(d_sigma), array(d_rgb)], warp_device(sigma))
        return (d_sigma if ctx.needs_input_grad[0] else None,
                d_rgb if ctx.needs_input_grad[1] else None, None, None, None, None)


def composite_warp(sigma: torch.Tensor, rgb: torch.Tensor, t_starts: torch.Tensor,
              t_ends: torch.Tensor, ray_indices: torch.Tensor, n_rays: int,
              background: Union[torch.Tensor, float] = 0.0) -> Dict[str, torch.Tensor]:
    """Volume-render packed samples (``sigma [M]``, ``rgb [M, 3]`` over ``[t_starts, t_ends]``
    ``[M]`` on rays ``ray_indices [M]``, sorted) into ``rgb [R, 3]``, ``opacity [R]``,
    ``depth [R]`` and per-sample ``weights [M]``, exactly like ``framework.rendering.compositing.composite``
    (same background forms: a float, ``[3]`` or ``[R, 3]``). Differentiable in sigma, rgb and
    the background."""
    if sigma.ndim != 1:
        raise InputError(f"composite sigma: expected shape [M], got {list(sigma.shape)}")
    m = sigma.shape[0]
    for name, t, shape in (("rgb", rgb, (m, 3)), ("t_starts", t_starts, (m,)),
                           ("t_ends", t_ends, (m,)), ("ray_indices", ray_indices, (m,))):
        if tuple(t.shape) != shape:
            raise InputError(f"composite {name}: expected shape {list(shape)}, "
                             f"got {list(t.shape)}")
    if t_starts.requires_grad or t_ends.requires_grad:
        raise InputError("composite kernels=warp: no gradient w.r.t. t_starts/t_ends; detach "
                         "them or use kernels=torch")
    if sigma.dtype in (torch.float16, torch.bfloat16):  # as the reference: float32 inside
        out = composite_warp(sigma.float(), rgb.float(), t_starts.float(), t_ends.float(),
                             ray_indices, n_rays, background)
        return {k: v.to(sigma.dtype) for k, v in out.items()}
    if sigma.dtype not in _DTYPES:
        raise InputError(f"composite kernels=warp: sigma must be a float tensor, got {sigma.dtype}")
    dt = sigma.dtype
    color, opacity, depth_sum, weights = _Composite.apply(
        sigma.contiguous(), rgb.to(dt).contiguous(), t_starts.to(dt).contiguous(),
        t_ends.to(dt).contiguous(), ray_indices.to(torch.int64).contiguous(), int(n_rays))
    depth = depth_sum / opacity.clamp(min=DEPTH_EPS)
    bg = torch.as_tensor(background, dtype=color.dtype, device=color.device)
    if bg.ndim and bg.shape not in ((3,), (n_rays, 3)):
        raise InputError(f"composite background: expected a float, [3] or [{n_rays}, 3]; "
                         f"got {list(bg.shape)}")
    return {"rgb": color + (1.0 - opacity)[:, None] * bg, "opacity": opacity, "depth": depth,
            "weights": weights}
