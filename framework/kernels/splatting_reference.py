"""3-D Gaussian splatting in plain torch: EWA projection, binning into pixel bands with a
per-band depth order, and the reference of the front-to-back blend (``splat_warp.py`` holds the
blend forward and backward as Warp kernels; this module needs no Warp, so ``kernels=torch``
runs without it).

The maths are 3DGS's (Kerbl et al. 2023; gsplat's ``_torch_impl.py`` conventions), in this
project's OpenCV cameras (x right, y down, z forward; pixel ``(col, row)`` has its centre at
``(col + 0.5, row + 0.5)``, as ``pixel_rays`` casts):

* **projection** (differentiable by autograd, ``[N]``-sized): ``p = R^T (x - t)``, the EWA
  Jacobian ``J`` of the perspective map at ``p`` (its ``x/z``, ``y/z`` clamped to 1.3x the
  view's half-extent, so splats far outside the frustum cannot blow up ``J``), ``Sigma' = J R^T
  Sigma R J^T + 0.3 I`` (the 0.3 px low-pass: a splat never gets thinner than a pixel) and its
  inverse (the conic). A splat covers the pixels whose centres lie in the axis-aligned box of
  its 3-sigma ellipse (``3 sqrt(Sigma'_xx)`` by ``3 sqrt(Sigma'_yy)``): its ``rect``. A splat
  whose centre is not ``NEAR`` in front of the camera (behind it, or on its plane) is culled;
* **binning** (no gradient): every (splat, band) pair, a band being ``BAND`` full rows of the
  view, sorted by band and, inside a band, by depth (a stable sort of depth-ordered pairs);
* **blending**, per pixel front to back over the splats whose rect holds it: ``alpha = min(0.99,
  o exp(-0.5 d^T conic d))``; splats with ``alpha < 1/255`` are skipped; the pixel stops before
  the splat that would take its transmittance below ``1e-4`` (that splat is not blended).
  ``rgb = sum w c + T bg``, ``opacity = 1 - T``, ``depth = sum w z``, and the count of blended
  splats (the ``samples_per_ray`` slot of the renderer).

Why bands, not 3DGS's 16x16 tiles, on a CPU: the kernel is splat-major inside a band (each
splat visits only the pixels of its rect), so the work is the splats' footprint, not every
pixel times every splat listed in its tile -- 10x fewer evaluations at 224^2 for the same
image; one thread per band keeps the per-pixel front-to-back order.
"""

from __future__ import annotations

import math
from typing import Callable, Dict, NamedTuple

import torch

from framework.core.errors import InputError

#: rows per band (the unit of work of one kernel thread)
BAND = 8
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
#: the most (splat, band) pairs one view may bin: a splat count or scales beyond it are
#: refused before the pairs are allocated (32 bytes each)
MAX_PAIRS = 1 << 26


class Projected(NamedTuple):
    """The splats in one view: pixel centres ``[N, 2]``, conics ``[N, 3]`` (a, b, c of the
    inverse 2-D covariance), camera depth ``z [N]``, and ``rect [N, 4]`` int32: the pixels
    ``x0 <= col < x1``, ``y0 <= row < y1`` it covers (empty when culled)."""

    means2d: torch.Tensor
    conics: torch.Tensor
    depths: torch.Tensor
    rect: torch.Tensor

    @property
    def visible(self) -> torch.Tensor:
        """``[N]`` bool: the splat covers at least one pixel."""
        r = self.rect
        return (r[:, 1] > r[:, 0]) & (r[:, 3] > r[:, 2])


class Bins(NamedTuple):
    """(splat, band) pairs sorted by band then depth: ``splat [E]`` ids, ``band_start [B + 1]``
    (band ``k``'s pairs are ``band_start[k]:band_start[k + 1]``); the view's size."""

    splat: torch.Tensor
    band_start: torch.Tensor
    bands: int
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
        m = means2d.detach()
        # pixel centres c + 0.5 within 3 sigma of the mean, per axis
        bound = torch.finfo(m.dtype).max
        half_x = 3.0 * a.detach().clamp(min=0).sqrt()
        half_y = 3.0 * c.detach().clamp(min=0).sqrt()
        x0 = torch.ceil(m[:, 0] - half_x - 0.5).clamp(-1, width).nan_to_num(0, -1, width)
        x1 = (torch.floor(m[:, 0] + half_x - 0.5) + 1).clamp(-1, width).nan_to_num(0, -1, width)
        y0 = torch.ceil(m[:, 1] - half_y - 0.5).clamp(-1, height).nan_to_num(0, -1, height)
        y1 = (torch.floor(m[:, 1] + half_y - 0.5) + 1).clamp(-1, height).nan_to_num(0, -1,
                                                                                     height)
        rect = torch.stack([x0.clamp(min=0), x1, y0.clamp(min=0), y1], 1).to(torch.int32)
        rect = torch.where((ok & (half_x < bound) & (half_y < bound))[:, None], rect,
                           torch.zeros_like(rect))
    return Projected(means2d, conics, z, rect)


@torch.no_grad()
def bin_bands(projected: Projected, height: int, width: int) -> Bins:
    """Every (splat, band) pair whose band the splat's rect touches, sorted by band and by
    depth within a band; refused (one line) beyond ``MAX_PAIRS``."""
    bands = math.ceil(height / BAND)
    rect = projected.rect.long()
    visible = projected.visible
    b0 = torch.div(rect[:, 2], BAND, rounding_mode="floor")
    b1 = torch.div(rect[:, 3] - 1, BAND, rounding_mode="floor") + 1
    count = torch.where(visible, b1 - b0, torch.zeros_like(b0))
    order = torch.argsort(projected.depths.detach(), stable=True)
    order = order[count[order] > 0]
    counts = count[order]
    total = int(counts.sum())
    if total > MAX_PAIRS:
        raise InputError(f"splatting: {total:,} (splat, band) pairs in one {width}x{height} "
                         f"view exceed the limit of {MAX_PAIRS:,} (splats too many or too large)")
    splat = torch.repeat_interleave(order, counts)
    local = torch.arange(total, device=rect.device) - torch.repeat_interleave(
        torch.cumsum(counts, 0) - counts, counts)
    band, perm = torch.sort(b0[splat] + local, stable=True)
    per_band = torch.bincount(band, minlength=bands)
    band_start = torch.cat([per_band.new_zeros(1), torch.cumsum(per_band, 0)])
    return Bins(splat[perm].to(torch.int32), band_start.to(torch.int32), bands, height, width)


def blend_reference(projected: Projected, opacities: torch.Tensor, colors: torch.Tensor,
                    background: torch.Tensor, bins: Bins) -> Dict[str, torch.Tensor]:
    """The same blend in plain torch (autograd), dense over chunks of pixels x every splat in
    depth order (each pixel sees the splats whose rect holds it): the kernels' reference and
    the ``kernels=torch`` fallback. ``bins`` only sizes the view here."""
    H, W = bins.height, bins.width
    means2d, conics, depths = projected.means2d, projected.conics, projected.depths
    dtype, device = means2d.dtype, means2d.device
    order = torch.argsort(depths.detach(), stable=True)
    order = order[projected.visible[order]]
    m, q, o, c, z = means2d[order], conics[order], opacities[order], colors[order], depths[order]
    rect = projected.rect[order].long()
    bg = background.to(dtype)
    chunk = max(1, (1 << 22) // max(1, len(order)))
    pieces = []
    for start in range(0, H * W, chunk):
        ids = torch.arange(start, min(start + chunk, H * W), device=device)
        col, row = ids % W, torch.div(ids, W, rounding_mode="floor")
        inside = (col[:, None] >= rect[:, 0]) & (col[:, None] < rect[:, 1]) & \
            (row[:, None] >= rect[:, 2]) & (row[:, None] < rect[:, 3])
        dx = (col.to(dtype) + 0.5)[:, None] - m[:, 0]
        dy = (row.to(dtype) + 0.5)[:, None] - m[:, 1]
        power = 0.5 * (q[:, 0] * dx * dx + q[:, 2] * dy * dy) + q[:, 1] * dx * dy
        alpha = (o * torch.exp(-power)).clamp(max=ALPHA_MAX)
        alpha = torch.where(inside & (power >= 0) & (alpha >= ALPHA_MIN), alpha,
                            torch.zeros_like(alpha))
        through = torch.cumprod(1.0 - alpha, dim=1)  # transmittance after each splat
        keep = through >= T_MIN  # the pixel stops before the first splat taking it below
        before = torch.cat([torch.ones_like(through[:, :1]), through[:, :-1]], 1)
        w = torch.where(keep, alpha * before, torch.zeros_like(alpha))
        T = torch.where(keep, 1.0 - alpha, torch.ones_like(alpha)).prod(1)
        pieces.append((w @ c + T[:, None] * bg, T, w @ z, (keep & (alpha > 0)).sum(1)))
    rgb, T, depth, count = (torch.cat(p) for p in zip(*pieces))
    return {"rgb": rgb, "T": T, "depth_sum": depth, "count": count.to(torch.int32)}


def project_splats(means: torch.Tensor, rotations: torch.Tensor, scales: torch.Tensor,
                   K: torch.Tensor, camera_to_head: torch.Tensor, height: int, width: int
                   ) -> Projected:
    """:func:`project` of Gaussians given as rotations ``[N, 3, 3]`` and standard deviations
    ``[N, 3]`` (``Sigma = R diag(s^2) R^T``)."""
    rs = rotations * scales[:, None, :]
    return project(means, rs @ rs.transpose(1, 2), K, camera_to_head, height, width)


class Splatter(NamedTuple):
    """One implementation of the two splatting stages with work to speed up:
    ``project(means, rotations, scales, K, camera_to_head, H, W) -> Projected`` and
    ``blend(projected, opacities, colors, background, bins) -> {rgb, T, depth_sum, count}``."""

    project: Callable
    blend: Callable

