"""The blend of 3-D Gaussian splatting (framework/kernels/splatting_reference.py has the
conventions, the projection and the binning) forward and backward as Warp kernels under a
torch autograd Function; ``blend_reference`` there is its plain-torch twin and the tests'
reference.

Forward: one thread per pixel, tile-major, front to back over its tile's depth-ordered list,
with the reference's skip and stop rules. Backward: the 3DGS reverse recurrence -- from each
pixel's last blended splat back to its first, ``T_i = T_{i+1} / (1 - alpha_i)`` and the
suffix sums of colour and depth behind ``i`` -- gives each (pixel, splat) pair's gradient;
they are summed per (tile, splat) entry (on CPU a tile's pixels run in one range: ranges are
cut at tile boundaries, so no two ranges write one entry) and per splat by ``index_add_`` in
torch, deterministically. A clamped ``alpha`` (0.99) passes no gradient, as in 3DGS.
"""

from __future__ import annotations

from typing import Dict

import torch
from torch.autograd.function import once_differentiable

from framework.kernels import splatting_reference as ref
from framework.kernels.splatting_reference import Bins, Projected
from framework.kernels.warp_runtime import array, device_of, launch, warp

wp = warp()
wp.set_module_options({"enable_backward": False})  # the backward is written by hand below

TILE = wp.constant(ref.TILE)
TILE_PIXELS = wp.constant(ref.TILE_PIXELS)
ALPHA_MIN = wp.constant(ref.ALPHA_MIN)
ALPHA_MAX = wp.constant(ref.ALPHA_MAX)
T_MIN = wp.constant(ref.T_MIN)


@wp.func
def _pixel_of(t: int, tiles_x: int):
    """Thread ``t`` (tile-major) -> its pixel (column, row)."""
    tile = t // TILE_PIXELS
    local = t - tile * TILE_PIXELS
    tx = tile - (tile // tiles_x) * tiles_x
    ty = tile // tiles_x
    return wp.vec2i(tx * TILE + local % TILE, ty * TILE + local // TILE)


@wp.kernel
def _blend_forward(first: int, tile_start: wp.array(dtype=wp.int32),
                   splat: wp.array(dtype=wp.int32), tiles_x: int, width: int, height: int,
                   means2d: wp.array(dtype=wp.vec2), conics: wp.array(dtype=wp.vec3),
                   opacities: wp.array(dtype=float), colors: wp.array(dtype=wp.vec3),
                   depths: wp.array(dtype=float), background: wp.vec3,
                   out_rgb: wp.array(dtype=wp.vec3), out_T: wp.array(dtype=float),
                   out_depth: wp.array(dtype=float), out_last: wp.array(dtype=wp.int32),
                   out_count: wp.array(dtype=wp.int32)):
    t = wp.tid() + first
    px = _pixel_of(t, tiles_x)
    if px[0] >= width or px[1] >= height:
        return
    p = px[1] * width + px[0]
    fx = float(px[0]) + 0.5
    fy = float(px[1]) + 0.5
    tile = t // TILE_PIXELS
    start = int(tile_start[tile])
    end = int(tile_start[tile + 1])
    T = float(1.0)
    rgb = wp.vec3(0.0, 0.0, 0.0)
    depth = float(0.0)
    last = start
    count = int(0)
    for k in range(start, end):
        g = int(splat[k])
        m = means2d[g]
        q = conics[g]
        dx = fx - m[0]
        dy = fy - m[1]
        power = 0.5 * (q[0] * dx * dx + q[2] * dy * dy) + q[1] * dx * dy
        if power < 0.0:
            continue
        alpha = wp.min(ALPHA_MAX, opacities[g] * wp.exp(-power))
        if alpha < ALPHA_MIN:
            continue
        next_T = T * (1.0 - alpha)
        if next_T < T_MIN:
            break
        w = alpha * T
        rgb = rgb + w * colors[g]
        depth = depth + w * depths[g]
        T = next_T
        last = k + 1
        count = count + 1
    out_rgb[p] = rgb + T * background
    out_T[p] = T
    out_depth[p] = depth
    out_last[p] = wp.int32(last)
    out_count[p] = wp.int32(count)


@wp.kernel
def _blend_backward(first: int, tile_start: wp.array(dtype=wp.int32),
                    splat: wp.array(dtype=wp.int32), tiles_x: int, width: int, height: int,
                    means2d: wp.array(dtype=wp.vec2), conics: wp.array(dtype=wp.vec3),
                    opacities: wp.array(dtype=float), colors: wp.array(dtype=wp.vec3),
                    depths: wp.array(dtype=float), background: wp.vec3,
                    out_T: wp.array(dtype=float), out_last: wp.array(dtype=wp.int32),
                    grad_rgb: wp.array(dtype=wp.vec3), grad_T: wp.array(dtype=float),
                    grad_depth: wp.array(dtype=float),
                    g_means2d: wp.array(dtype=wp.vec2), g_conics: wp.array(dtype=wp.vec3),
                    g_opacities: wp.array(dtype=float), g_colors: wp.array(dtype=wp.vec3),
                    g_depths: wp.array(dtype=float)):
    """Per (tile, splat) entry gradients; every pixel of a tile adds into its tile's entries
    (atomics on CUDA; on CPU one tile's pixels run in one range, serially)."""
    t = wp.tid() + first
    px = _pixel_of(t, tiles_x)
    if px[0] >= width or px[1] >= height:
        return
    p = px[1] * width + px[0]
    fx = float(px[0]) + 0.5
    fy = float(px[1]) + 0.5
    tile = t // TILE_PIXELS
    start = int(tile_start[tile])
    T_final = out_T[p]
    T = T_final
    gc = grad_rgb[p]
    gd = grad_depth[p]
    gT = grad_T[p]
    behind_rgb = T_final * background  # colour of everything behind splat k (and the bg)
    behind_depth = float(0.0)
    k = int(out_last[p]) - 1
    while k >= start:
        g = int(splat[k])
        m = means2d[g]
        q = conics[g]
        dx = fx - m[0]
        dy = fy - m[1]
        power = 0.5 * (q[0] * dx * dx + q[2] * dy * dy) + q[1] * dx * dy
        if power >= 0.0:
            G = wp.exp(-power)
            raw = opacities[g] * G
            alpha = wp.min(ALPHA_MAX, raw)
            if alpha >= ALPHA_MIN:
                T = T / (1.0 - alpha)
                w = alpha * T
                c = colors[g]
                wp.atomic_add(g_colors, k, w * gc)
                wp.atomic_add(g_depths, k, w * gd)
                d_alpha = T * (wp.dot(c, gc) + depths[g] * gd) - \
                    (wp.dot(behind_rgb, gc) + behind_depth * gd + gT * T_final) / (1.0 - alpha)
                behind_rgb = behind_rgb + w * c
                behind_depth = behind_depth + w * depths[g]
                if raw < ALPHA_MAX:
                    wp.atomic_add(g_opacities, k, d_alpha * G)
                    d_power = -d_alpha * alpha
                    wp.atomic_add(g_conics, k, wp.vec3(0.5 * dx * dx, dx * dy, 0.5 * dy * dy)
                                  * d_power)
                    wp.atomic_add(g_means2d, k, wp.vec2(-(q[0] * dx + q[1] * dy),
                                                        -(q[1] * dx + q[2] * dy)) * d_power)
        k = k - 1


def _tile_launch(kernel, bins: Bins, inputs, device: str) -> None:
    """One thread per pixel slot of every tile; on CPU the ranges are whole tiles."""
    n_tiles = bins.tiles_x * bins.tiles_y
    launch(kernel, n_tiles * TILE_PIXELS, inputs, device, align=TILE_PIXELS)


def _f32(x: torch.Tensor) -> torch.Tensor:
    return x.detach().to(torch.float32).contiguous()


class _FusedBlend(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means2d, conics, opacities, colors, depths, background, bins: Bins):
        device = device_of(means2d)
        P = bins.height * bins.width
        f = means2d.new_zeros
        out_rgb, out_T, out_depth = f(P, 3), f(P), f(P)
        out_last = torch.zeros(P, dtype=torch.int32, device=means2d.device)
        out_count = torch.zeros(P, dtype=torch.int32, device=means2d.device)
        ins = [_f32(means2d), _f32(conics), _f32(opacities), _f32(colors), _f32(depths)]
        bg = wp.vec3(*[float(v) for v in background.detach().cpu().reshape(3)])
        common = [array(bins.tile_start), array(bins.splat), bins.tiles_x, bins.width,
                  bins.height, array(ins[0], wp.vec2), array(ins[1], wp.vec3), array(ins[2]),
                  array(ins[3], wp.vec3), array(ins[4]), bg]
        _tile_launch(_blend_forward, bins, common + [
            array(out_rgb, wp.vec3), array(out_T), array(out_depth), array(out_last),
            array(out_count)], device)
        ctx.bins, ctx.common, ctx.device = bins, common, device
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
        _tile_launch(_blend_backward, bins, ctx.common + [
            array(out_T), array(out_last), array(g_rgb, wp.vec3), array(grads[0]),
            array(grads[1]), array(e_means, wp.vec2), array(e_conics, wp.vec3), array(e_opac),
            array(e_colors, wp.vec3), array(e_depths)], ctx.device)
        ids = bins.splat.long()

        def gather(entry, like):
            return torch.zeros_like(like).index_add_(0, ids, entry)
        return (gather(e_means, means2d), gather(e_conics, conics), gather(e_opac, opacities),
                gather(e_colors, colors), gather(e_depths, depths), None, None)


def blend_fused(projected: Projected, opacities: torch.Tensor, colors: torch.Tensor,
                background: torch.Tensor, bins: Bins) -> Dict[str, torch.Tensor]:
    """The Warp blend: ``{rgb [P, 3], T [P], depth_sum [P], count [P]}`` over the view's
    pixels in row-major order (P = H W); differentiable in the projected splats' means, conics
    and depths, their opacities and colours."""
    rgb, T, depth, count = _FusedBlend.apply(projected.means2d, projected.conics, opacities,
                                             colors, projected.depths, background, bins)
    return {"rgb": rgb, "T": T, "depth_sum": depth, "count": count}


