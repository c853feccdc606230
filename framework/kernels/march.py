"""Fused inference marchers. ``march_baked``: one Warp thread per ray does the occupancy-grid
march, the per-frame warp (observed -> canonical), the sparse baked-grid lookup and the
compositing with early termination; ``march_baked_torch`` is the same algorithm in plain torch
(the reference and the fallback). ``march_rounds``: the same march for a field evaluated in
torch (``field=nerf``): kernels emit a round of samples per live ray and composite the field's
answers, torch evaluates the field in one batch per round.

The rule, per ray (``OccupancySampler.sample`` at inference, ``cone_angle = 0``, followed by
``AvatarGraph._deferred``):

1. clip ``[near, far]`` to the tightest box around the occupied cells: ``t0, t1`` (no samples
   unless ``t1 > t0``);
2. candidate steps ``k = 0 .. ceil(s1 - s0) - 1`` with ``s = t / step``: the interval
   ``[max((s0 + k) step, t0), min(min(s0 + k + 1, s1) step, t1)]``, kept if it is not empty and
   its midpoint's occupancy cell (``floor((x - lo) / (hi - lo) res)``, clamped) is occupied;
3. the midpoint is warped by trilinear interpolation of the frame's warp grid (the warped
   vertices of a lattice of its own resolution, ``framework/geometry/warp_lattice.py``
   ``FrameWarp``), if given, then looked up in the baked grid
   (``trilinear_corners``: raw density and features; ``sigma = exp(min(raw, 15))``);
4. front to back, a sample is composited while the transmittance in front of it is
   ``>= early_stop_eps`` (the sampler's ``early_stop_eps``; the composited weights, opacity
   and depth are ``framework.rendering.compositing.composite``'s).

The kernel skips an empty occupancy cell in one step (a DDA: from a probe in an empty cell it
jumps to the first step whose midpoint can lie beyond the cell's exit, less 1 % of a step for
rounding), and an empty 8^3 block of cells (a macro cell, ``MACRO_FACTOR``) in one step when
the probe's block is empty too; the reference tests every step: both keep the same samples,
except where a midpoint lies within float rounding of a cell face on a ray grazing that face.

Outputs per ray: ``features`` = ``sum w f`` (not normalised: ``_deferred`` shades
``features / opacity.clamp(min=1e-6)``), ``opacity``, ``depth`` (``sum w t_mid / max(opacity,
1e-10)``) and the number of samples composited. Inference only: no gradients; float32.
"""

# No `from __future__ import annotations`: Warp evaluates the closure kernel's annotations,
# which name the kernel factory's local types.
import dataclasses
import functools
from dataclasses import dataclass
from typing import Callable, Dict, Optional, Sequence, Tuple

import torch

from framework.core.contracts import OccupancyGrid, Rays, SparseGrid
from framework.core.errors import InputError
from framework.geometry import grid
from framework.geometry.warp_lattice import FrameWarp
from framework.kernels.composite_warp import DEPTH_EPS, TAU_MAX, one_minus_exp
from framework.kernels.warp_runtime import array, warp_device, launch, warp

wp = warp()
wp.set_module_options({"enable_backward": False})

#: trunc_exp's clamp of the raw density (plugins/fields/nerf.py TRUNC_EXP_MAX).
MAX_LOG_DENSITY = 15.0
#: the DDA lands this fraction of a step before a cell's computed exit (float rounding).
_DDA_MARGIN = 1e-2
_BAD_RAYS = "rays contain NaN or inf (origins, dirs, near; far may be inf, not NaN)"

#: ``field_fn(x [N, 3], ray_ids [N]) -> (sigma [N], values [N, C])`` of :func:`march_rounds`
FieldFn = Callable[[torch.Tensor, torch.Tensor], Tuple[torch.Tensor, torch.Tensor]]

_vec8i = wp.types.vector(length=8, dtype=wp.int32)
_vec8f = wp.types.vector(length=8, dtype=wp.float32)


@dataclass
class MarchResult:
    """Per ray ``[R]``: composited ``features [R, F]`` (``sum w f``), ``opacity``, ``depth``
    and ``samples`` (int32, samples composited)."""

    features: torch.Tensor
    opacity: torch.Tensor
    depth: torch.Tensor
    samples: torch.Tensor


@wp.func
def _slab(o: float, d: float, lo: float, hi: float):
    """Entry and exit ``t`` of one axis' slab (``ray_aabb``: a parallel ray inside the slab is
    unconstrained, outside it misses)."""
    if d == 0.0:
        if o >= lo and o <= hi:
            return -wp.inf, wp.inf
        return wp.inf, -wp.inf
    a = (lo - o) / d
    b = (hi - o) / d
    return wp.min(a, b), wp.max(a, b)


@wp.func
def _corners(x: wp.vec3, lo: wp.vec3, hi: wp.vec3, res: int, index: wp.array(dtype=wp.int32),
             rows: int):
    """Table rows and trilinear weights of the 8 vertices of ``x``'s cell
    (``bake.trilinear_corners``; corner ``4i + 2j + k``); rows clamped into the table, so no
    index volume can make the kernel read outside it."""
    u = wp.cw_div(x - lo, hi - lo) * float(res)
    top = float(res)
    ux = wp.clamp(u[0], 0.0, top)
    uy = wp.clamp(u[1], 0.0, top)
    uz = wp.clamp(u[2], 0.0, top)
    cx = wp.min(wp.floor(ux), top - 1.0)
    cy = wp.min(wp.floor(uy), top - 1.0)
    cz = wp.min(wp.floor(uz), top - 1.0)
    fx = ux - cx
    fy = uy - cy
    fz = uz - cz
    ix = wp.clamp(int(cx), 0, res - 1)  # NaN-proof
    iy = wp.clamp(int(cy), 0, res - 1)
    iz = wp.clamp(int(cz), 0, res - 1)
    n = res + 1
    ids = _vec8i()
    ws = _vec8f()
    for c in range(8):
        i = c >> 2
        j = (c >> 1) & 1
        k = c & 1
        ws[c] = (wp.where(i == 1, fx, 1.0 - fx) * wp.where(j == 1, fy, 1.0 - fy)
                 * wp.where(k == 1, fz, 1.0 - fz))
        ids[c] = wp.clamp(index[((ix + i) * n + iy + j) * n + iz + k], 0, rows - 1)
    return ids, ws


@wp.func
def _clip(o: wp.vec3, d: wp.vec3, near: float, far: float, lo: wp.vec3, hi: wp.vec3):
    """``(t0, t1)``: ``[near, far]`` cut to the box (``clip_rays``); no samples unless
    ``t1 > t0``."""
    t_in = float(-wp.inf)
    t_out = float(wp.inf)
    for a in range(3):
        tn, tf = _slab(o[a], d[a], lo[a], hi[a])
        t_in = wp.max(t_in, tn)
        t_out = wp.min(t_out, tf)
    return wp.max(near, t_in), wp.min(far, t_out)


@wp.func
def _next_sample(k: int, count: int, t0: float, t1: float, step: float, o: wp.vec3,
                 d: wp.vec3, occ: wp.array(dtype=wp.uint8), occ_lo: wp.vec3, occ_hi: wp.vec3,
                 occ_res: int, macro: wp.array(dtype=wp.uint8), factor: int):
    """From candidate step ``k`` on, the first step kept by rule 2: ``(k, t_start, t_end,
    t_mid, midpoint)``; ``k >= count`` when the ray has none left. An empty cell is left in
    one step (DDA): to the first step whose midpoint can lie past the cell's exit -- past the
    exit of its whole macro cell (``factor`` cells per side, ``macro`` their occupancy) when
    that is empty too, so a ray crosses open space in a few jumps, not one per cell."""
    s0 = t0 / step
    s1 = t1 / step
    cell_size = (occ_hi - occ_lo) / float(occ_res)
    ts = float(0.0)
    te = float(0.0)
    mid = float(0.0)
    p = o
    found = int(0)
    while k < count and found == 0:
        sa = s0 + float(k)
        ts = wp.max(sa * step, t0)
        te = wp.min(wp.min(sa + 1.0, s1) * step, t1)
        mid = 0.5 * (ts + te)
        p = o + d * mid
        u = wp.cw_div(p - occ_lo, occ_hi - occ_lo) * float(occ_res)
        cx = wp.clamp(int(wp.floor(u[0])), 0, occ_res - 1)
        cy = wp.clamp(int(wp.floor(u[1])), 0, occ_res - 1)
        cz = wp.clamp(int(wp.floor(u[2])), 0, occ_res - 1)
        if occ[(cx * occ_res + cy) * occ_res + cz] == wp.uint8(0):
            macro_res = occ_res / factor
            mx = cx / factor
            my = cy / factor
            mz = cz / factor
            span = float(1.0)  # the empty box left: one cell, or its empty macro cell
            cell = wp.vec3(float(cx), float(cy), float(cz))
            if macro[(mx * macro_res + my) * macro_res + mz] == wp.uint8(0):
                span = float(factor)
                cell = wp.vec3(float(mx), float(my), float(mz))
            t_exit = float(wp.inf)
            for a in range(3):  # the face the ray leaves through, per axis
                if d[a] != 0.0:
                    face = (cell[a] + wp.where(d[a] > 0.0, 1.0, 0.0)) * span
                    t_exit = wp.min(t_exit, (occ_lo[a] + face * cell_size[a] - o[a]) / d[a])
            target = wp.min((t_exit - t0) / step, float(count)) - 0.5 - _DDA_MARGIN
            k = wp.max(k + 1, int(wp.ceil(target)))
        elif te > ts:
            found = 1
        else:
            k += 1
    return k, ts, te, mid, p


@wp.func
def _bad_ray(o: wp.vec3, d: wp.vec3, near: float, far: float):
    """NaN or inf in the origin, direction or near, or NaN far (``Rays.check``: far may be
    inf). Checked in the kernels, so the frame makes no extra torch pass over the rays."""
    ok = wp.isfinite(o) and wp.isfinite(d) and wp.isfinite(near) and not wp.isnan(far)
    return not ok


@wp.func
def _steps(t0: float, t1: float, step: float):
    """Candidate steps of the clipped ray (``ceil(s1 - s0)``, 0 when it misses)."""
    if t1 > t0:
        return int(wp.ceil(t1 / step - t0 / step))
    return 0


@wp.func
def _absorb(trans: float, optical: float, tau: float):
    """A sample's weight and the optical depth / transmittance behind it (``composite``)."""
    w = trans * one_minus_exp(tau)
    behind = optical + wp.min(tau, TAU_MAX)
    return w, behind, wp.exp(-behind)


@functools.lru_cache(maxsize=None)
def _baked_kernel(nf: int):
    """The fused baked-field kernel for ``nf`` features: a row of the feature table is a
    ``vector(nf)``, so the features of a sample and of the ray accumulate in registers.
    Compiled per ``nf`` on first use."""
    vec = wp.types.vector(length=nf, dtype=wp.float32)

    @wp.kernel(module="unique", enable_backward=False)
    def march(first: int, origins: wp.array(dtype=wp.vec3), dirs: wp.array(dtype=wp.vec3),
              near: wp.array(dtype=float), far: wp.array(dtype=float),
              box_lo: wp.vec3, box_hi: wp.vec3,
              occ: wp.array(dtype=wp.uint8), occ_lo: wp.vec3, occ_hi: wp.vec3, occ_res: int,
              macro: wp.array(dtype=wp.uint8), factor: int, use_warp: int, warp_lo: wp.vec3, warp_hi: wp.vec3, warp_res: int,
              warp_index: wp.array(dtype=wp.int32), warp_table: wp.array(dtype=wp.vec3),
              index: wp.array(dtype=wp.int32), density: wp.array(dtype=float),
              features: wp.array(dtype=vec), baked_lo: wp.vec3, baked_hi: wp.vec3,
              baked_res: int, step: float, early_stop_eps: float, max_log_density: float,
              out_features: wp.array(dtype=vec), out_opacity: wp.array(dtype=float),
              out_depth: wp.array(dtype=float), out_samples: wp.array(dtype=int),
              bad: wp.array(dtype=int)):
        r = wp.tid() + first
        o = origins[r]
        d = dirs[r]
        t0, t1 = _clip(o, d, near[r], far[r], box_lo, box_hi)
        count = _steps(t0, t1, step)
        if _bad_ray(o, d, near[r], far[r]):
            bad[0] = 1  # the same store from any thread: a benign race
            count = 0
        acc = vec()
        opacity = float(0.0)
        depth_sum = float(0.0)
        n = int(0)
        optical = float(0.0)
        trans = float(1.0)
        k = int(0)
        while k < count:
            k, ts, te, mid, p = _next_sample(k, count, t0, t1, step, o, d, occ, occ_lo,
                                             occ_hi, occ_res, macro, factor)
            if k < count:
                x = p
                if use_warp != 0:
                    wrows, wws = _corners(p, warp_lo, warp_hi, warp_res, warp_index,
                                          warp_table.shape[0])
                    x = wp.vec3(0.0)
                    for c in range(8):
                        x = x + wws[c] * warp_table[wrows[c]]
                rows, ws = _corners(x, baked_lo, baked_hi, baked_res, index, density.shape[0])
                raw = float(0.0)
                v = vec()
                for c in range(8):
                    raw += ws[c] * density[rows[c]]
                    v = v + ws[c] * features[rows[c]]
                w, optical, trans = _absorb(trans, optical,
                                            wp.exp(wp.min(raw, max_log_density)) * (te - ts))
                acc = acc + w * v
                opacity += w
                depth_sum += w * mid
                n += 1
                if trans < early_stop_eps:
                    break
                k += 1
        out_features[r] = acc
        out_opacity[r] = opacity
        out_depth[r] = depth_sum / wp.max(opacity, DEPTH_EPS)
        out_samples[r] = n

    return march, vec


@wp.kernel
def _rounds_start(first: int, origins: wp.array(dtype=wp.vec3), dirs: wp.array(dtype=wp.vec3),
                  near: wp.array(dtype=float), far: wp.array(dtype=float), box_lo: wp.vec3,
                  box_hi: wp.vec3, step: float, t0s: wp.array(dtype=float),
                  t1s: wp.array(dtype=float), counts: wp.array(dtype=int),
                  bad: wp.array(dtype=int)):
    r = wp.tid() + first
    t0, t1 = _clip(origins[r], dirs[r], near[r], far[r], box_lo, box_hi)
    t0s[r] = t0
    t1s[r] = t1
    counts[r] = _steps(t0, t1, step)
    if _bad_ray(origins[r], dirs[r], near[r], far[r]):
        bad[0] = 1
        counts[r] = 0


@wp.kernel
def _rounds_emit(first: int, live: wp.array(dtype=int), origins: wp.array(dtype=wp.vec3),
                 dirs: wp.array(dtype=wp.vec3), t0s: wp.array(dtype=float),
                 t1s: wp.array(dtype=float), counts: wp.array(dtype=int),
                 ks: wp.array(dtype=int), occ: wp.array(dtype=wp.uint8), occ_lo: wp.vec3,
                 occ_hi: wp.vec3, occ_res: int, macro: wp.array(dtype=wp.uint8), factor: int,
                 step: float, per_round: int,
                 positions: wp.array2d(dtype=wp.vec3), t_starts: wp.array2d(dtype=float),
                 t_ends: wp.array2d(dtype=float), emitted: wp.array(dtype=int)):
    """Live ray ``j``: its next ``per_round`` kept steps into row ``j`` of the round's slab."""
    j = wp.tid() + first
    r = live[j]
    count = counts[r]
    k = ks[r]
    n = int(0)
    while n < per_round and k < count:
        k, ts, te, mid, p = _next_sample(k, count, t0s[r], t1s[r], step, origins[r], dirs[r],
                                         occ, occ_lo, occ_hi, occ_res, macro, factor)
        if k < count:
            positions[j, n] = p
            t_starts[j, n] = ts
            t_ends[j, n] = te
            n += 1
            k += 1
    ks[r] = k
    emitted[j] = n


@wp.kernel
def _rounds_absorb(first: int, live: wp.array(dtype=int), emitted: wp.array(dtype=int),
                   offsets: wp.array(dtype=int), sigma: wp.array(dtype=float),
                   values: wp.array2d(dtype=float), t_starts: wp.array2d(dtype=float),
                   t_ends: wp.array2d(dtype=float), counts: wp.array(dtype=int),
                   ks: wp.array(dtype=int), early_stop_eps: float,
                   optical: wp.array(dtype=float), trans: wp.array(dtype=float),
                   out_values: wp.array2d(dtype=float), out_opacity: wp.array(dtype=float),
                   depth_sum: wp.array(dtype=float), out_samples: wp.array(dtype=int),
                   alive: wp.array(dtype=int)):
    """Live ray ``j``: composite its evaluated samples (rows ``offsets[j] ..``) front to back
    while the transmittance allows; the ray stays alive if it has steps left and light."""
    j = wp.tid() + first
    r = live[j]
    nv = values.shape[1]
    t = trans[r]
    od = optical[r]
    for n in range(emitted[j]):
        if t >= early_stop_eps:
            i = offsets[j] + n
            ts = t_starts[j, n]
            te = t_ends[j, n]
            w, od, t = _absorb(t, od, sigma[i] * (te - ts))
            for c in range(nv):
                out_values[r, c] = out_values[r, c] + w * values[i, c]
            out_opacity[r] = out_opacity[r] + w
            depth_sum[r] = depth_sum[r] + w * (0.5 * (ts + te))
            out_samples[r] = out_samples[r] + 1
    trans[r] = t
    optical[r] = od
    alive[j] = wp.where(t >= early_stop_eps and ks[r] < counts[r], 1, 0)


def _check_march(where: str, rays: Rays, occupancy: OccupancyGrid,
                 tables: Sequence[Tuple[str, torch.Tensor, Tuple[int, ...]]] = ()) -> None:
    """The rays' and the occupancy grid's shapes, and ``tables``' ``(name, tensor, shape)``,
    and the kernels' rule of fixed steps, as one line naming the input."""
    r = rays.origins.shape[0] if rays.origins.ndim == 2 else -1
    shapes = [("rays.origins", rays.origins, (r, 3)), ("rays.directions", rays.directions, (r, 3)),
              ("rays.near", rays.near, (r,)), ("rays.far", rays.far, (r,)),
              ("occupancy.occupied", occupancy.occupied, (occupancy.res ** 3,)), *tables]
    for name, t, shape in shapes:
        if tuple(t.shape) != shape or min(shape) < 0:
            raise InputError(f"{where} {name}: expected shape {list(shape)}, "
                             f"got {list(t.shape)}")
    if occupancy.cone_angle != 0:
        raise InputError(f"{where}: the kernels march fixed steps (cone_angle 0), the "
                         f"occupancy grid's cone_angle is {occupancy.cone_angle}")


def _check_inputs(rays: Rays, occupancy: OccupancyGrid, baked: SparseGrid,
                  warp: Optional[FrameWarp]) -> None:
    """:func:`_check_march` with the baked tables and the warp grid, and the kernel's
    trunc_exp density."""
    features = baked.features
    tables = [("baked.index", baked.index, ((baked.res + 1) ** 3,)),
              ("baked.density", baked.density, (features.shape[0],)),
              ("baked.features", features, (baked.density.shape[0], features.shape[-1]))]
    if warp is not None:
        lattice = warp.lattice
        tables += [("warp.lattice.index", lattice.index, ((lattice.res + 1) ** 3,)),
                   ("warp.table", warp.table, (warp.table.shape[0], 3))]
    _check_march("march_baked", rays, occupancy, tables)
    if baked.density.shape[0] == 0:
        raise InputError("march_baked: the baked tables need at least the empty row 0")
    if baked.activation != "trunc_exp":
        raise InputError(f"march_baked: the kernel's density is trunc_exp, the grid's is "
                         f"{baked.activation!r}")


def _raise_if_bad(bad: torch.Tensor, where: str) -> None:
    """After a kernel that checked the rays (``_bad_ray``)."""
    if int(bad[0]):
        raise InputError(f"{where}: {_BAD_RAYS}")


def _check_rays(origins, dirs, near, far, where: str) -> None:
    """``_bad_ray`` in torch, for the torch reference."""
    finite = all(torch.isfinite(t).all() for t in (origins, dirs, near) if t.numel())
    if not finite or (far.numel() and torch.isnan(far).any()):
        raise InputError(f"{where}: {_BAD_RAYS}")


def march_baked(rays: Rays, occupancy: OccupancyGrid, baked: SparseGrid,
                warp: Optional[FrameWarp] = None) -> MarchResult:
    """Render ``rays`` through a baked field (the module docstring's rule) with the fused kernel.

    ``occupancy``: the sampler's grid in observed space (its cells, box, ``step_size`` and
    ``early_stop_eps`` are the marching rule); ``baked``: the deferred field's sparse grid in
    canonical space (``SparseGrid``, row 0 the empty row); ``warp``: the frame's warp grid
    (``framework/geometry/warp_lattice.py`` ``FrameWarp``, on a lattice of its own resolution
    over the occupancy grid's box), None for a rigid avatar. :func:`march_baked_torch` is the
    reference with the same arguments; ``BAKED_MARCHERS`` names both.
    """
    _check_inputs(rays, occupancy, baked, warp)
    return _march_warp(rays, occupancy, baked, warp)


#: occupancy cells per side of a macro cell (the DDA's second level), where it divides the grid
MACRO_FACTOR = 8


def _macro_args(occupancy: OccupancyGrid) -> list:
    """The kernels' macro level: the grid's ``MACRO_FACTOR^3`` blocks where the factor divides
    it, else 1 (the macro grid is the grid itself: one level); the grid keeps the blocks, so
    a frame's views pool them once."""
    factor = MACRO_FACTOR if occupancy.res % MACRO_FACTOR == 0 else 1
    macro = occupancy.occupied_blocks(factor).to(torch.uint8).contiguous()
    return [array(macro), factor]


def _vec(t: torch.Tensor):
    """A kernel's ``wp.vec3`` argument from 3 numbers (a box corner)."""
    return wp.vec3(*t.float().tolist())


def _empty(origins: torch.Tensor, num_features: int) -> MarchResult:
    r = origins.shape[0]
    zeros = origins.new_zeros(r)
    return MarchResult(origins.new_zeros(r, num_features), zeros, zeros.clone(),
                       torch.zeros(r, dtype=torch.int32, device=origins.device))


def _march_warp(rays: Rays, occupancy: OccupancyGrid, baked: SparseGrid,
                warp: Optional[FrameWarp]) -> MarchResult:
    origins, features = rays.origins, baked.features
    r, nf = len(origins), features.shape[1]
    occ_box = occupancy.occupied_box()
    if occ_box is None or r == 0:
        return _empty(origins, nf)
    if nf == 0:  # a vector(0) is no Warp type: march one zero feature, return none
        one = dataclasses.replace(baked, features=features.new_zeros(len(features), 1))
        out = _march_warp(rays, occupancy, one, warp)
        out.features = out.features[:, :0]
        return out
    out = MarchResult(origins.new_empty(r, nf), origins.new_empty(r), origins.new_empty(r),
                      torch.empty(r, dtype=torch.int32, device=origins.device))
    bad = torch.zeros(1, dtype=torch.int32, device=origins.device)
    f32, i32 = torch.float32, torch.int32

    def arr(t, dtype, wtype=None):
        return array(t.to(dtype).contiguous(), wtype)

    if warp is not None:
        lattice = warp.lattice
        warp_args = [1, _vec(lattice.aabb[:3]), _vec(lattice.aabb[3:]), int(lattice.res),
                     arr(lattice.index, i32), arr(warp.table, f32, wp.vec3)]
    else:
        warp_args = [0, _vec(occupancy.aabb[:3]), _vec(occupancy.aabb[3:]), 1,
                     arr(baked.index[:1], i32), arr(origins[:1], f32, wp.vec3)]
    occ_aabb = occupancy.aabb
    kernel, vec = _baked_kernel(nf)
    launch(kernel, r,
           [arr(origins, f32, wp.vec3), arr(rays.directions, f32, wp.vec3),
            arr(rays.near, f32), arr(rays.far, f32),
            _vec(occ_box[:3]), _vec(occ_box[3:]), arr(occupancy.occupied, torch.uint8),
            _vec(occ_aabb[:3]), _vec(occ_aabb[3:]), int(occupancy.res),
            *_macro_args(occupancy), *warp_args,
            arr(baked.index, i32), arr(baked.density, f32), arr(features, f32, vec),
            _vec(baked.aabb[:3]), _vec(baked.aabb[3:]), int(baked.res),
            float(occupancy.step_size), float(occupancy.early_stop_eps),
            float(MAX_LOG_DENSITY), array(out.features, vec),
            array(out.opacity), array(out.depth), array(out.samples), array(bad)],
           warp_device(origins))
    _raise_if_bad(bad, "march_baked")
    return out


@torch.no_grad()
def march_baked_torch(rays: Rays, occupancy: OccupancyGrid, baked: SparseGrid,
                      warp: Optional[FrameWarp] = None) -> MarchResult:
    """The same rule in plain torch, vectorised over rays one step ``k`` at a time, testing
    every step (no DDA): slow, the reference. Arguments as :func:`march_baked`."""
    from framework.geometry.aabb import ray_aabb

    _check_inputs(rays, occupancy, baked, warp)
    origins, dirs, near, far = rays.origins, rays.directions, rays.near, rays.far
    _check_rays(origins, dirs, near, far, "march_baked")
    out = _empty(origins, baked.features.shape[1])
    occ_box = occupancy.occupied_box()
    if occ_box is None or not len(origins):
        return out
    step, eps = occupancy.step_size, occupancy.early_stop_eps
    t_enter, t_exit = ray_aabb(origins, dirs, occ_box)
    t0, t1 = torch.maximum(near, t_enter), torch.minimum(far, t_exit)
    s0, s1 = t0 / step, t1 / step
    count = torch.where(t1 > t0, torch.ceil(s1 - s0), torch.zeros_like(s0)).long()
    optical = origins.new_zeros(len(origins))
    depth_sum = origins.new_zeros(len(origins))
    occupied = occupancy.occupied.bool()
    for k in range(int(count.max()) if len(count) else 0):
        sa = s0 + k
        ts = torch.maximum(sa * step, t0)
        te = torch.minimum(torch.minimum(sa + 1, s1) * step, t1)
        mid = 0.5 * (ts + te)
        pos = origins + dirs * mid[:, None]
        cell = grid.cell_of(pos, occupancy.aabb, occupancy.res)
        trans = torch.exp(-optical)
        live = (k < count) & occupied[cell] & (te > ts) & (trans >= eps)
        ids = torch.nonzero(live).squeeze(1)
        if not len(ids):
            continue
        x = pos[ids] if warp is None else warp.apply(pos[ids])
        rows, w = grid.trilinear_corners(x, baked.aabb, baked.res, baked.index)
        sigma = torch.exp((baked.density[rows] * w).sum(dim=1).clamp(max=MAX_LOG_DENSITY))
        feats = torch.bmm(w[:, None, :], baked.features[rows]).squeeze(1)
        tau = sigma * (te - ts)[ids]
        weight = trans[ids] * -torch.expm1(-tau)
        out.features.index_add_(0, ids, weight[:, None] * feats)
        out.opacity.index_add_(0, ids, weight)
        depth_sum.index_add_(0, ids, weight * mid[ids])
        out.samples[ids] += 1
        optical.index_add_(0, ids, tau.clamp(max=TAU_MAX))
    out.depth = depth_sum / out.opacity.clamp(min=DEPTH_EPS)
    return out


#: the baked march each ``kernels`` value (``torch | warp``) names: the fused kernel, or the
#: reference it is tested against
BAKED_MARCHERS: Dict[str, Callable[..., MarchResult]] = {"warp": march_baked,
                                                         "torch": march_baked_torch}


@torch.no_grad()
def march_rounds(rays: Rays, occupancy: OccupancyGrid, field_fn: FieldFn, num_values: int, *,
                 samples_per_round: int = 8) -> MarchResult:
    """The same march for a field evaluated in torch (``field=nerf``), in rounds: per round a
    kernel emits each live ray's next ``samples_per_round`` kept steps (rule 2, DDA), torch
    evaluates ``field_fn(midpoints [N, 3], ray_ids [N]) -> (sigma [N], values [N, C])`` on all
    of them at once (deformer and field, with the rays' own view directions and codes), and a
    kernel composites them front to back and retires rays that are opaque or done.

    Equal to ``OccupancySampler.sample`` with early termination (its rounds are rounds of kept
    steps too) followed by compositing ``values`` like colour; ``features`` of the result is
    ``sum w values`` (add ``(1 - opacity) background`` for an image). The torch counterpart is
    that sampler path. ``occupancy`` as in :func:`march_baked`; inference only, float32.
    """
    origins, dirs, near, far = rays.origins, rays.directions, rays.near, rays.far
    occ_mask, occ_aabb, occ_res = occupancy.occupied, occupancy.aabb, occupancy.res
    step, early_stop_eps = occupancy.step_size, occupancy.early_stop_eps
    _check_march("march_rounds", rays, occupancy)
    r = origins.shape[0]
    if samples_per_round < 1:
        raise InputError(f"march_rounds samples_per_round must be >= 1, got {samples_per_round}")
    out = _empty(origins, num_values)
    occ_box = occupancy.occupied_box()
    if occ_box is None or r == 0:
        return out
    device, f32 = warp_device(origins), torch.float32
    o, d = origins.to(f32).contiguous(), dirs.to(f32).contiguous()
    rays = [array(o, wp.vec3), array(d, wp.vec3)]
    zeros = o.new_zeros(r)
    t0s, t1s, optical, depth_sum = zeros.clone(), zeros.clone(), zeros.clone(), zeros.clone()
    trans = torch.ones_like(zeros)
    counts = torch.zeros(r, dtype=torch.int32, device=o.device)
    ks = torch.zeros_like(counts)
    bad = torch.zeros(1, dtype=torch.int32, device=o.device)
    launch(_rounds_start, r, [*rays, array(near.to(f32).contiguous()),
                              array(far.to(f32).contiguous()), _vec(occ_box[:3]),
                              _vec(occ_box[3:]), float(step), array(t0s), array(t1s),
                              array(counts), array(bad)], device)
    _raise_if_bad(bad, "march_rounds")
    occ = [array(occ_mask.to(torch.uint8).contiguous()), _vec(occ_aabb[:3]), _vec(occ_aabb[3:]),
           int(occ_res), *_macro_args(occupancy), float(step)]
    k_round = int(samples_per_round)
    live = torch.nonzero(counts > 0).squeeze(1).to(torch.int32)
    while len(live):
        n_live = len(live)
        pos = o.new_empty(n_live, k_round, 3)
        ts, te = o.new_empty(n_live, k_round), o.new_empty(n_live, k_round)
        emitted = torch.empty(n_live, dtype=torch.int32, device=o.device)
        launch(_rounds_emit, n_live, [array(live), *rays, array(t0s), array(t1s), array(counts),
                                      array(ks), *occ, k_round, array(pos, wp.vec3), array(ts),
                                      array(te), array(emitted)], device)
        slot = torch.arange(k_round, device=o.device)[None, :] < emitted[:, None]
        flat = torch.nonzero(slot.reshape(-1)).squeeze(1)
        ray_ids = live.long()[flat // k_round]
        sigma, values = field_fn(pos.reshape(-1, 3)[flat], ray_ids)
        _check_field(sigma, values, len(flat), num_values)
        offsets = (torch.cumsum(emitted, 0) - emitted).to(torch.int32)
        alive = torch.empty_like(emitted)
        launch(_rounds_absorb, n_live,
               [array(live), array(emitted), array(offsets),
                array(sigma.to(f32).contiguous()), array(values.to(f32).contiguous()),
                array(ts), array(te), array(counts), array(ks), float(early_stop_eps),
                array(optical), array(trans), array(out.features), array(out.opacity),
                array(depth_sum), array(out.samples), array(alive)], device)
        live = live[alive.bool()]
    out.depth = depth_sum / out.opacity.clamp(min=DEPTH_EPS)
    return out


def _check_field(sigma: torch.Tensor, values: torch.Tensor, n: int, num_values: int) -> None:
    """``field_fn``'s output, checked as ``composite`` checks its inputs."""
    if tuple(sigma.shape) != (n,) or tuple(values.shape) != (n, num_values):
        raise InputError(f"march_rounds field_fn: expected sigma [{n}] and values "
                         f"[{n}, {num_values}], got {list(sigma.shape)} and {list(values.shape)}")
    if n and torch.isnan(sigma).any():
        raise InputError("march_rounds: sigma contains NaN (the field produced an invalid density)")
    if n and (sigma < 0).any():
        raise InputError("march_rounds: sigma must be >= 0 (apply the field's density activation)")
