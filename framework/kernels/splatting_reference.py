"""3-D Gaussian splatting in plain torch: EWA projection, tile binning with a per-tile depth
order, and the reference of the front-to-back blend (``splatting.py`` holds the blend forward
and backward as Warp kernels; this module needs no Warp, so ``kernels=torch`` runs without it).

The maths are 3DGS's (Kerbl et al. 2023; gsplat's ``_torch_impl.py`` conventions), in this
project's OpenCV cameras (x right, y down, z forward; pixel ``(col, row)`` has its centre at
``(col + 0.5, row + 0.5)``, as ``pixel_rays`` casts):

* **projection** (torch, differentiable by autograd, ``[N]``-sized): ``p = R^T (x - t)``, the
  EWA Jacobian ``J`` of the perspective map at ``p`` (its ``x/z``, ``y/z`` clamped to 1.3x the
  view's half-extent, so splats far outside the frustum cannot blow up ``J``), ``Sigma' = J R^T
  Sigma R J^T + 0.3 I`` (the 0.3 px low-pass: a splat never gets thinner than a pixel), its
  inverse (the conic) and a radius of 3 standard deviations of the larger axis. A splat whose
  centre is not ``NEAR`` in front of the camera (behind it, or on its plane) is culled;
* **binning** (torch, no gradient): every (splat, 16x16 tile) pair its 3-sigma square touches,
  sorted by tile and, inside a tile, by depth (a stable sort of the depth-ordered pairs);
* **blending** (one thread per pixel, tile-major): front to back over its tile's list,
  ``alpha = min(0.99, o exp(-0.5 d^T conic d))``; splats with ``alpha < 1/255`` are skipped; the
  pixel stops before the splat that would take its transmittance below ``1e-4`` (that splat is
  not blended). ``rgb = sum w c + T bg``, ``opacity = 1 - T``, ``depth = sum w z``, and the count
  of blended splats (the ``samples_per_ray`` slot of the renderer).

Backward: the 3DGS reverse recurrence -- from each pixel's last blended splat back to its first,
``T_i = T_{i+1} / (1 - alpha_i)``, the suffix sums of colour and depth behind ``i`` -- gives the
gradient of every (pixel, splat) pair; they are summed per (tile, splat) entry (a tile's pixels
run in one CPU range: ranges are cut at tile boundaries, so no two ranges write one entry) and
per splat by ``index_add_`` in torch, deterministically. A clamped ``alpha`` (0.99) passes no
gradient, as in 3DGS.
"""

from __future__ import annotations

import math
from typing import Callable, Dict, NamedTuple

import torch

from framework.core.errors import InputError

TILE = 16
#: pixels per tile (one thread each)
TILE_PIXELS = TILE * TILE
#: the low-pass added to every projected covariance, in pixels^2
LOW_PASS = 0.3
#: splats fainter than this at a pixel are skipped there
ALPHA_MIN = 1.0 / 255.0
#: a splat's opacity at its centre is clamped to this (its gradient stops there)
ALPHA_MAX = 0.99
#: a pixel stops before the splat that would take its transmittance below this
T_MIN = 1e-4
#: a splat's centre must be this far (m) in front of the camera
NEAR = 0.01
#: the most (splat, tile) pairs one view may bin: a splat count or scales beyond it are
#: refused before the pairs are allocated (32 bytes each)
MAX_PAIRS = 1 << 26


class Projected(NamedTuple):
    """The splats in one view: pixel centres ``[N, 2]``, conics ``[N, 3]`` (a, b, c of the
    inverse 2-D covariance), camera depth ``z [N]``, pixel radius ``[N]`` (0: culled)."""

    means2d: torch.Tensor
    conics: torch.Tensor
    depths: torch.Tensor
    radii: torch.Tensor


class Bins(NamedTuple):
    """(splat, tile) pairs sorted by tile then depth: ``splat [E]`` ids, ``tile_start [T + 1]``
    (tile ``k``'s pairs are ``tile_start[k]:tile_start[k + 1]``); the view's tile grid."""

    splat: torch.Tensor
    tile_start: torch.Tensor
    tiles_x: int
    tiles_y: int
    height: int
    width: int


def project(means: torch.Tensor, covariances: torch.Tensor, K: torch.Tensor,
            camera_to_head: torch.Tensor, height: int, width: int) -> Projected:
    """Head-frame Gaussians ``means [N, 3]``, ``covariances [N, 3, 3]`` seen by a pinhole camera
    ``K [3, 3]``, ``camera_to_head [4, 4]`` (differentiable in means, covariances and camera)."""
    R, t = camera_to_head[:3, :3], camera_to_head[:3, 3]
    p = (means - t) @ R  # R^T (x - t), row vectors
    z = p[:, 2]
    front = z > NEAR
    zs = torch.where(front, z, torch.ones_like(z))
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    # the Jacobian at a clamped direction (gsplat's rule): splats far off-screen stay finite
    lim_x = (1.3 * width / 2 + (width / 2 - cx).abs()) / fx
    lim_y = (1.3 * height / 2 + (height / 2 - cy).abs()) / fy
    tx = (p[:, 0] / zs).clamp(-lim_x, lim_x)
    ty = (p[:, 1] / zs).clamp(-lim_y, lim_y)
    zero = torch.zeros_like(zs)
    J = torch.stack([torch.stack([fx / zs, zero, -fx * tx / zs], -1),
                     torch.stack([zero, fy / zs, -fy * ty / zs], -1)], 1)  # [N, 2, 3]
    M = J @ R.T  # [N, 2, 3]: head -> camera -> image
    cov2 = M @ covariances @ M.transpose(1, 2)
    a = cov2[:, 0, 0] + LOW_PASS
    b = cov2[:, 0, 1]
    c = cov2[:, 1, 1] + LOW_PASS
    det = a * c - b * b
    ok = front & (det > 0) & torch.isfinite(det)
    inv = 1.0 / torch.where(ok, det, torch.ones_like(det))
    conics = torch.stack([c * inv, -b * inv, a * inv], -1)
    means2d = torch.stack([fx * p[:, 0] / zs + cx, fy * p[:, 1] / zs + cy], -1)
    with torch.no_grad():
        mid = 0.5 * (a + c)
        lam = mid + (mid * mid - det).clamp(min=0.1).sqrt()
        radii = torch.ceil(3.0 * lam.clamp(min=0).sqrt())
        m = means2d.detach()
        on_screen = (m[:, 0] + radii > 0) & (m[:, 0] - radii < width) & \
            (m[:, 1] + radii > 0) & (m[:, 1] - radii < height)
        radii = torch.where(ok & on_screen & torch.isfinite(radii), radii, torch.zeros_like(radii))
    return Projected(means2d, conics, z, radii)


@torch.no_grad()
def bin_tiles(projected: Projected, height: int, width: int) -> Bins:
    """Every (splat, tile) pair whose tile the splat's 3-sigma square touches, sorted by tile
    and by depth within a tile; refused (one line) beyond ``MAX_PAIRS``."""
    tiles_x, tiles_y = math.ceil(width / TILE), math.ceil(height / TILE)
    m, r = projected.means2d.detach(), projected.radii
    device = m.device
    x0 = torch.floor((m[:, 0] - r) / TILE).clamp(0, tiles_x).long()
    x1 = (torch.floor((m[:, 0] + r) / TILE) + 1).clamp(0, tiles_x).long()
    y0 = torch.floor((m[:, 1] - r) / TILE).clamp(0, tiles_y).long()
    y1 = (torch.floor((m[:, 1] + r) / TILE) + 1).clamp(0, tiles_y).long()
    span = (x1 - x0).clamp(min=0)
    count = torch.where(r > 0, span * (y1 - y0).clamp(min=0), torch.zeros_like(span))
    order = torch.argsort(projected.depths.detach(), stable=True)
    order = order[count[order] > 0]
    counts = count[order]
    total = int(counts.sum())
    if total > MAX_PAIRS:
        raise InputError(f"splatting: {total:,} (splat, tile) pairs in one {width}x{height} "
                         f"view exceed the limit of {MAX_PAIRS:,} (splats too many or too large)")
    splat = torch.repeat_interleave(order, counts)
    local = torch.arange(total, device=device) - torch.repeat_interleave(
        torch.cumsum(counts, 0) - counts, counts)
    width_of = span[splat]
    tile = (y0[splat] + local // width_of) * tiles_x + x0[splat] + local % width_of
    tile, perm = torch.sort(tile, stable=True)
    splat = splat[perm]
    per_tile = torch.bincount(tile, minlength=tiles_x * tiles_y)
    tile_start = torch.cat([per_tile.new_zeros(1), torch.cumsum(per_tile, 0)])
    return Bins(splat.to(torch.int32), tile_start.to(torch.int32), tiles_x, tiles_y, height,
                width)


def blend_reference(projected: Projected, opacities: torch.Tensor, colors: torch.Tensor,
                    background: torch.Tensor, bins: Bins) -> Dict[str, torch.Tensor]:
    """The same blend in plain torch (autograd), one tile at a time: the kernels' reference
    and the ``kernels=torch`` fallback."""
    H, W = bins.height, bins.width
    dtype, device = projected.means2d.dtype, projected.means2d.device
    rgb = torch.zeros(H * W, 3, dtype=dtype, device=device)
    T_out = torch.ones(H * W, dtype=dtype, device=device)
    depth = torch.zeros(H * W, dtype=dtype, device=device)
    count = torch.zeros(H * W, dtype=torch.int32, device=device)
    starts = bins.tile_start.tolist()
    rows, cols = torch.meshgrid(torch.arange(TILE, device=device),
                                torch.arange(TILE, device=device), indexing="ij")
    local = torch.stack([cols.reshape(-1), rows.reshape(-1)], 1)
    parts = []
    for tile in range(bins.tiles_x * bins.tiles_y):
        s, e = starts[tile], starts[tile + 1]
        pix = local + torch.tensor([tile % bins.tiles_x, tile // bins.tiles_x],
                                   device=device) * TILE
        pix = pix[(pix[:, 0] < W) & (pix[:, 1] < H)]
        ids = pix[:, 1] * W + pix[:, 0]
        if e == s:
            parts.append((ids, None))
            continue
        g = bins.splat[s:e].long()
        d = (pix.to(dtype) + 0.5)[:, None, :] - projected.means2d[g][None]  # [p, n, 2]
        q = projected.conics[g]
        power = 0.5 * (q[:, 0] * d[..., 0] ** 2 + q[:, 2] * d[..., 1] ** 2) + \
            q[:, 1] * d[..., 0] * d[..., 1]
        alpha = (opacities[g] * torch.exp(-power)).clamp(max=ALPHA_MAX)
        alpha = torch.where((power >= 0) & (alpha >= ALPHA_MIN), alpha, torch.zeros_like(alpha))
        through = torch.cumprod(1.0 - alpha, dim=1)  # transmittance after each splat
        keep = through >= T_MIN  # the pixel stops before the first splat taking it below
        before = torch.cat([torch.ones_like(through[:, :1]), through[:, :-1]], 1)
        w = torch.where(keep, alpha * before, torch.zeros_like(alpha))
        T = torch.where(keep, 1.0 - alpha, torch.ones_like(alpha)).prod(1)
        parts.append((ids, (w @ colors[g] + T[:, None] * background.to(dtype), T,
                            w @ projected.depths[g], (keep & (alpha > 0)).sum(1))))
    for ids, values in parts:
        if values is None:
            rgb = rgb.index_copy(0, ids, background.to(dtype).expand(len(ids), 3))
            continue
        c, T, z, n = values
        rgb = rgb.index_copy(0, ids, c)
        T_out = T_out.index_copy(0, ids, T)
        depth = depth.index_copy(0, ids, z)
        count[ids] = n.to(torch.int32)
    return {"rgb": rgb, "T": T_out, "depth_sum": depth, "count": count}




def blender(kernels: str) -> Callable:
    """The blend ``kernels`` names: ``warp`` (framework/kernels/splatting.py, imported here
    so that ``torch`` never imports Warp) or ``torch`` (:func:`blend_reference`)."""
    if kernels == "warp":
        from framework.kernels.splatting import blend_fused

        return blend_fused
    return blend_reference
