"""The blend of 3-D Gaussian splatting (framework/kernels/splatting_reference.py has the
conventions, the projection and the binning) forward and backward as Warp kernels under a
torch autograd Function; ``blend_reference`` there is its plain-torch twin and the tests'
reference.

One thread per band of ``BAND`` rows, splat-major inside it: the band's splats in depth
order, each visiting the pixels of its rect in the band; a pixel keeps its transmittance, a
stop flag and its last blended splat. Forward obeys the reference's skip and stop rules.
Backward walks the band's splats back to front with the 3DGS reverse recurrence per pixel --
``T_i = T_{i+1} / (1 - alpha_i)`` and the suffix sums of colour and depth behind ``i`` -- and
sums each splat's gradient over its pixels into its (band, splat) entry: each entry is written
by one thread once, so no atomics are needed on CPU or CUDA, and ``index_add_`` in torch sums
the entries per splat deterministically. A clamped ``alpha`` (0.99) passes no gradient, as in
3DGS.
"""

from __future__ import annotations

from typing import Dict

import torch
from torch.autograd.function import once_differentiable

from framework.kernels import splatting_reference as ref
from framework.kernels.splatting_reference import Bins, Projected
from framework.kernels.warp_runtime import array, warp_device, launch, warp

wp = warp()
wp.set_module_options({"enable_backward": False})  # the backward is written by hand below

BAND = wp.constant(ref.BAND)
NEAR = wp.constant(ref.NEAR)
LOW_PASS = wp.constant(ref.LOW_PASS)
ALPHA_MIN = wp.constant(ref.ALPHA_MIN)
ALPHA_MAX = wp.constant(ref.ALPHA_MAX)
T_MIN = wp.constant(ref.T_MIN)


@wp.struct
class BandedSplats:
    """One view's splats in bands, as both blend kernels read them."""

    band_start: wp.array(dtype=wp.int32)
    splat: wp.array(dtype=wp.int32)
    rects: wp.array(dtype=wp.vec4i)
    width: int
    height: int
    means2d: wp.array(dtype=wp.vec2)
    conics: wp.array(dtype=wp.vec3)
    opacities: wp.array(dtype=float)
    colors: wp.array(dtype=wp.vec3)
    depths: wp.array(dtype=float)
    background: wp.vec3


@wp.func
def _falloff(s: BandedSplats, g: int, x: int, y: int):
    """Splat ``g`` at pixel ``(x, y)``: ``(G, alpha, dx, dy)`` with ``G = exp(-power)`` and
    ``alpha = min(0.99, o G)``; alpha is 0 where the pixel skips the splat (negative power or
    alpha < 1/255), the one rule both kernels apply."""
    m = s.means2d[g]
    q = s.conics[g]
    dx = float(x) + 0.5 - m[0]
    dy = float(y) + 0.5 - m[1]
    power = 0.5 * (q[0] * dx * dx + q[2] * dy * dy) + q[1] * dx * dy
    G = wp.exp(-power)
    alpha = wp.min(ALPHA_MAX, s.opacities[g] * G)
    if power < 0.0 or alpha < ALPHA_MIN:
        alpha = 0.0
    return wp.vec4(G, alpha, dx, dy)


@wp.kernel
def _blend_forward(first: int, s: BandedSplats,
                   out_rgb: wp.array(dtype=wp.vec3), out_T: wp.array(dtype=float),
                   out_depth: wp.array(dtype=float), out_last: wp.array(dtype=wp.int32),
                   out_count: wp.array(dtype=wp.int32), stopped: wp.array(dtype=wp.int32)):
    """Band ``b``'s pixels (outputs zeroed, ``out_T`` 1, by the caller)."""
    b = wp.tid() + first
    y_lo = b * BAND
    y_hi = wp.min(y_lo + BAND, s.height)
    for k in range(int(s.band_start[b]), int(s.band_start[b + 1])):
        g = int(s.splat[k])
        r = s.rects[g]
        c = s.colors[g]
        z = s.depths[g]
        for y in range(wp.max(r[2], y_lo), wp.min(r[3], y_hi)):
            for x in range(r[0], r[1]):
                p = y * s.width + x
                if stopped[p] != 0:
                    continue
                alpha = _falloff(s, g, x, y)[1]
                if alpha == 0.0:
                    continue
                T = out_T[p]
                next_T = T * (1.0 - alpha)
                if next_T < T_MIN:
                    stopped[p] = 1
                    continue
                w = alpha * T
                out_rgb[p] = out_rgb[p] + w * c
                out_depth[p] = out_depth[p] + w * z
                out_T[p] = next_T
                out_last[p] = wp.int32(k + 1)
                out_count[p] = out_count[p] + 1
    for y in range(y_lo, y_hi):
        for x in range(s.width):
            p = y * s.width + x
            out_rgb[p] = out_rgb[p] + out_T[p] * s.background


@wp.kernel
def _blend_backward(first: int, s: BandedSplats,
                    out_T: wp.array(dtype=float), out_last: wp.array(dtype=wp.int32),
                    grad_rgb: wp.array(dtype=wp.vec3), grad_T: wp.array(dtype=float),
                    grad_depth: wp.array(dtype=float),
                    T_now: wp.array(dtype=float), behind_rgb: wp.array(dtype=wp.vec3),
                    behind_depth: wp.array(dtype=float),
                    g_means2d: wp.array(dtype=wp.vec2), g_conics: wp.array(dtype=wp.vec3),
                    g_opacities: wp.array(dtype=float), g_colors: wp.array(dtype=wp.vec3),
                    g_depths: wp.array(dtype=float)):
    """Band ``b``'s (band, splat) entries; ``T_now`` starts as ``out_T``, ``behind_rgb`` as
    ``out_T * background``, ``behind_depth`` at 0 (the caller's copies)."""
    b = wp.tid() + first
    y_lo = b * BAND
    y_hi = wp.min(y_lo + BAND, s.height)
    k = int(s.band_start[b + 1]) - 1
    while k >= int(s.band_start[b]):
        g = int(s.splat[k])
        r = s.rects[g]
        q = s.conics[g]
        raw_max = s.opacities[g]
        c = s.colors[g]
        z = s.depths[g]
        acc_m = wp.vec2(0.0, 0.0)
        acc_q = wp.vec3(0.0, 0.0, 0.0)
        acc_o = float(0.0)
        acc_c = wp.vec3(0.0, 0.0, 0.0)
        acc_z = float(0.0)
        for y in range(wp.max(r[2], y_lo), wp.min(r[3], y_hi)):
            for x in range(r[0], r[1]):
                p = y * s.width + x
                if k >= int(out_last[p]):  # after the pixel's last blended splat
                    continue
                f = _falloff(s, g, x, y)
                G = f[0]
                alpha = f[1]
                dx = f[2]
                dy = f[3]
                if alpha == 0.0:
                    continue
                raw = raw_max * G
                T = T_now[p] / (1.0 - alpha)
                T_now[p] = T
                w = alpha * T
                gc = grad_rgb[p]
                gd = grad_depth[p]
                acc_c = acc_c + w * gc
                acc_z = acc_z + w * gd
                d_alpha = T * (wp.dot(c, gc) + z * gd) - (
                    wp.dot(behind_rgb[p], gc) + behind_depth[p] * gd + grad_T[p] * out_T[p]
                ) / (1.0 - alpha)
                behind_rgb[p] = behind_rgb[p] + w * c
                behind_depth[p] = behind_depth[p] + w * z
                if raw < ALPHA_MAX:
                    acc_o = acc_o + d_alpha * G
                    d_power = -d_alpha * alpha
                    acc_q = acc_q + wp.vec3(0.5 * dx * dx, dx * dy, 0.5 * dy * dy) * d_power
                    acc_m = acc_m - wp.vec2(q[0] * dx + q[1] * dy, q[1] * dx + q[2] * dy) * \
                        d_power
        g_means2d[k] = acc_m
        g_conics[k] = acc_q
        g_opacities[k] = acc_o
        g_colors[k] = acc_c
        g_depths[k] = acc_z
        k = k - 1


def _band_launch(kernel, bins: Bins, inputs, device: str) -> None:
    """One thread per band (bands differ in cost: the pool balances small ranges)."""
    launch(kernel, bins.bands, inputs, device, grain=1)


@wp.kernel
def _project_forward(first: int, means: wp.array(dtype=wp.vec3),
                     rotations: wp.array(dtype=wp.mat33), scales: wp.array(dtype=wp.vec3),
                     R: wp.mat33, t: wp.vec3, fx: float, fy: float, cx: float, cy: float,
                     lim_x: float, lim_y: float, width: int, height: int,
                     out_means2d: wp.array(dtype=wp.vec2), out_conics: wp.array(dtype=wp.vec3),
                     out_depths: wp.array(dtype=float), out_rects: wp.array(dtype=wp.vec4i)):
    """One thread per splat: the reference's ``project`` (its rules, in float32)."""
    i = wp.tid() + first
    p = wp.transpose(R) * (means[i] - t)
    z = p[2]
    out_depths[i] = z
    out_rects[i] = wp.vec4i(0, 0, 0, 0)
    out_conics[i] = wp.vec3(0.0, 0.0, 0.0)
    if not (z > NEAR):
        out_means2d[i] = wp.vec2(cx, cy)
        return
    out_means2d[i] = wp.vec2(fx * p[0] / z + cx, fy * p[1] / z + cy)
    tx = wp.clamp(p[0] / z, -lim_x, lim_x)
    ty = wp.clamp(p[1] / z, -lim_y, lim_y)
    J = wp.mat33(fx / z, 0.0, -fx * tx / z, 0.0, fy / z, -fy * ty / z, 0.0, 0.0, 0.0)
    s = scales[i]
    rs = rotations[i] * wp.diag(s)
    M = J * wp.transpose(R)
    cov = M * (rs * wp.transpose(rs)) * wp.transpose(M)
    a = cov[0, 0] + LOW_PASS
    b = cov[0, 1]
    c = cov[1, 1] + LOW_PASS
    det = a * c - b * b
    if not (det > 0.0) or not wp.isfinite(det):
        return
    out_conics[i] = wp.vec3(c / det, -b / det, a / det)
    half_x = 3.0 * wp.sqrt(wp.max(a, 0.0))
    half_y = 3.0 * wp.sqrt(wp.max(c, 0.0))
    m = out_means2d[i]
    if not (wp.isfinite(half_x) and wp.isfinite(half_y) and wp.isfinite(m[0])
            and wp.isfinite(m[1])):
        return
    w = float(width)
    h = float(height)
    x0 = wp.clamp(wp.ceil(m[0] - half_x - 0.5), 0.0, w)
    x1 = wp.clamp(wp.floor(m[0] + half_x - 0.5) + 1.0, -1.0, w)
    y0 = wp.clamp(wp.ceil(m[1] - half_y - 0.5), 0.0, h)
    y1 = wp.clamp(wp.floor(m[1] + half_y - 0.5) + 1.0, -1.0, h)
    out_rects[i] = wp.vec4i(int(x0), int(x1), int(y0), int(y1))


def project_fused(means: torch.Tensor, rotations: torch.Tensor, scales: torch.Tensor,
                  K: torch.Tensor, camera_to_head: torch.Tensor, height: int, width: int
                  ) -> Projected:
    """The reference's ``project_splats`` as one Warp kernel, for views nobody differentiates
    (inference): under autograd with a tensor that needs a gradient (training, a refined
    camera) it is the torch projection, whose backward autograd derives."""
    inputs = (means, rotations, scales, K, camera_to_head)
    if torch.is_grad_enabled() and any(t.requires_grad for t in inputs):
        return ref.project_splats(means, rotations, scales, K, camera_to_head, height, width)
    device = warp_device(means)
    n = len(means)
    f = means.new_zeros
    out = Projected(f(n, 2), f(n, 3), f(n), torch.zeros(n, 4, dtype=torch.int32,
                                                       device=means.device))
    Kc, T = K.detach().double().cpu(), camera_to_head.detach().to(torch.float32).cpu()
    fx, fy, cx, cy = (float(Kc[0, 0]), float(Kc[1, 1]), float(Kc[0, 2]), float(Kc[1, 2]))
    lim_x = (1.3 * width / 2 + abs(width / 2 - cx)) / fx
    lim_y = (1.3 * height / 2 + abs(height / 2 - cy)) / fy
    launch(_project_forward, n, [
        array(_f32(means), wp.vec3), array(_f32(rotations), wp.mat33),
        array(_f32(scales), wp.vec3), wp.mat33(*T[:3, :3].reshape(-1).tolist()),
        wp.vec3(*T[:3, 3].tolist()), fx, fy, cx, cy, lim_x, lim_y, width, height,
        array(out.means2d, wp.vec2), array(out.conics, wp.vec3), array(out.depths),
        array(out.rect, wp.vec4i)], device, grain=4096)
    return out


def _f32(x: torch.Tensor) -> torch.Tensor:
    return x.detach().to(torch.float32).contiguous()


class _FusedBlend(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means2d, conics, opacities, colors, depths, background, bins: Bins,
                rects):
        device = warp_device(means2d)
        P = bins.height * bins.width
        f = means2d.new_zeros
        out_rgb, out_T, out_depth = f(P, 3), means2d.new_ones(P), f(P)
        out_last, out_count, stopped = (torch.zeros(P, dtype=torch.int32,
                                                    device=means2d.device) for _ in range(3))
        ins = [_f32(means2d), _f32(conics), _f32(opacities), _f32(colors), _f32(depths)]
        banded = BandedSplats()
        banded.band_start, banded.splat = array(bins.band_start), array(bins.splat)
        banded.rects, banded.width, banded.height = array(rects, wp.vec4i), bins.width, bins.height
        banded.means2d, banded.conics = array(ins[0], wp.vec2), array(ins[1], wp.vec3)
        banded.opacities, banded.colors = array(ins[2]), array(ins[3], wp.vec3)
        banded.depths = array(ins[4])
        banded.background = wp.vec3(*[float(v) for v in background.detach().cpu().reshape(3)])
        common = [banded]
        _band_launch(_blend_forward, bins, common + [
            array(out_rgb, wp.vec3), array(out_T), array(out_depth), array(out_last),
            array(out_count), array(stopped)], device)
        ctx.bins, ctx.common, ctx.device, ctx.background = bins, common, device, ins[0].new_tensor(
            [float(v) for v in background.detach().cpu().reshape(3)])
        ctx.save_for_backward(*ins, out_T, out_last)
        ctx.mark_non_differentiable(out_count)
        return out_rgb, out_T, out_depth, out_count

    @staticmethod
    @once_differentiable
    def backward(ctx, g_rgb, g_T, g_depth, _g_count):
        bins = ctx.bins
        means2d, conics, opacities, colors, depths, out_T, out_last = ctx.saved_tensors
        E = len(bins.splat)
        f = means2d.new_zeros
        e_means, e_conics, e_opac, e_colors, e_depths = f(E, 2), f(E, 3), f(E), f(E, 3), f(E)
        grads = [torch.zeros_like(out_T) if g is None else _f32(g) for g in (g_T, g_depth)]
        g_rgb = torch.zeros_like(colors[:1]).expand(len(out_T), 3).contiguous() \
            if g_rgb is None else _f32(g_rgb)
        T_now = out_T.clone()
        behind_rgb = (out_T[:, None] * ctx.background).contiguous()
        behind_depth = torch.zeros_like(out_T)
        _band_launch(_blend_backward, bins, ctx.common + [
            array(out_T), array(out_last), array(g_rgb, wp.vec3), array(grads[0]),
            array(grads[1]), array(T_now), array(behind_rgb, wp.vec3), array(behind_depth),
            array(e_means, wp.vec2), array(e_conics, wp.vec3), array(e_opac),
            array(e_colors, wp.vec3), array(e_depths)], ctx.device)
        ids = bins.splat.long()

        def gather(entry, like):
            return torch.zeros_like(like).index_add_(0, ids, entry)
        return (gather(e_means, means2d), gather(e_conics, conics), gather(e_opac, opacities),
                gather(e_colors, colors), gather(e_depths, depths), None, None, None)


def blend_fused(projected: Projected, opacities: torch.Tensor, colors: torch.Tensor,
                background: torch.Tensor, bins: Bins) -> Dict[str, torch.Tensor]:
    """The Warp blend: ``{rgb [P, 3], T [P], depth_sum [P], count [P]}`` over the view's
    pixels in row-major order (P = H W); differentiable in the projected splats' means, conics
    and depths, their opacities and colours."""
    rgb, T, depth, count = _FusedBlend.apply(projected.means2d, projected.conics, opacities,
                                             colors, projected.depths, background, bins,
                                             projected.rect.contiguous())
    return {"rgb": rgb, "T": T, "depth_sum": depth, "count": count}


