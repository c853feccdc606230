"""Fewer rays per view: render only where the head can be, optionally at a lower resolution.

Why: the sampler already gives rays that miss the occupied box no samples, but a full 224^2 view
still generates, clips, chunks and composites 50k rays. Here rays are cast only inside

* the head's **projected bounds**: the 8 corners of the occupied box (the sampler's
  ``occupied_box``, else the scene box) projected into the image; their bounding rectangle
  holds every pixel whose ray can meet the box (the box is convex), so the rest of the image is
  the background exactly as an uncropped render would give it;
* optionally a **mask**, e.g. the previous live frame's opacity dilated by a few pixels
  (:func:`dilated_mask`): an approximation, whose cost is measured in ``bench/realtime.py``;

and ``scale > 1`` renders ``H/scale x W/scale`` and upsamples bilinearly (quality measured).

:class:`FrameWarpGrid` cuts the per-sample deformer work: once per frame it warps the vertices
of the occupancy grid's occupied cells (every sample lies in one, the sampler drops the rest)
and each sample then interpolates its canonical point trilinearly -- 8 gathers instead of the
k-node blend, twice per sample (early termination and shading). An approximation of a smooth
warp at the grid's cell size; its cost in PSNR is measured in ``bench/realtime.py``.
"""

from __future__ import annotations

import math
from typing import Dict, Optional, Tuple

import torch
import torch.nn.functional as F

from framework.core.contracts import Deformer, Rays, check_tensor
from framework.core.errors import InputError


def projected_bounds(K: torch.Tensor, camera_to_head: torch.Tensor, box: torch.Tensor,
                     height: int, width: int) -> Optional[Tuple[int, int, int, int]]:
    """Pixel rectangle ``(x0, y0, x1, y1)`` (half-open) covering the projection of ``box [6]``;
    the whole image when a corner lies behind the camera; None when the box is off-screen."""
    from framework.geometry.rigid import invert_rigid

    check_tensor("K", K, (3, 3))
    check_tensor("camera_to_head", camera_to_head, (4, 4))
    check_tensor("box", box, (6,))
    lo, hi = box[:3], box[3:]
    corners = torch.stack([torch.where(torch.tensor(bits, device=box.device).bool(), hi, lo)
                           for bits in ((0, 0, 0), (0, 0, 1), (0, 1, 0), (0, 1, 1), (1, 0, 0),
                                        (1, 0, 1), (1, 1, 0), (1, 1, 1))]).to(K)
    head_to_camera = invert_rigid(camera_to_head.to(K))
    cam = corners @ head_to_camera[:3, :3].T + head_to_camera[:3, 3]
    if (cam[:, 2] <= 0).any():
        return 0, 0, width, height
    uv = (cam @ K.T)[:, :2] / cam[:, 2:3]
    x0, y0 = (math.floor(v) for v in uv.amin(0).tolist())
    x1, y1 = (math.floor(v) + 1 for v in uv.amax(0).tolist())
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, width), min(y1, height)
    if x0 >= x1 or y0 >= y1:
        return None
    return x0, y0, x1, y1


def dilated_mask(opacity: torch.Tensor, radius: int, threshold: float = 0.01) -> torch.Tensor:
    """Pixels ``[H, W]`` (bool) within ``radius`` pixels of one with opacity above
    ``threshold``: where the next live frame's head can be if it moves less than that."""
    check_tensor("opacity", opacity, (None, None))
    if radius < 0:
        raise InputError(f"mask radius must be >= 0, got {radius}")
    grown = F.max_pool2d((opacity > threshold).float()[None, None], 2 * radius + 1, stride=1,
                         padding=radius)
    return grown[0, 0] > 0


def _occupied_box(graph) -> torch.Tensor:
    box = getattr(graph.sampler, "occupied_box", None)
    box = box() if box is not None else None
    return graph.aabb if box is None else box


@torch.no_grad()
def render_view_fast(graph, K: torch.Tensor, camera_to_head: torch.Tensor, height: int,
                     width: int, code: Optional[torch.Tensor], background: torch.Tensor,
                     cull: bool = True, mask: Optional[torch.Tensor] = None, scale: int = 1,
                     chunk: int = 16384) -> Dict[str, torch.Tensor]:
    """Like ``AvatarGraph.render_view`` (rgb ``[H,W,3]``, opacity, depth, samples per ray
    ``[H,W]``), casting rays only inside the projected bounds (``cull``) and ``mask [H, W]``,
    at ``1/scale`` of the resolution (upsampled bilinearly; ``samples_per_ray`` is then per
    output pixel, so its mean stays the samples spent per pixel of the view)."""
    from framework.geometry.cameras import pixel_rays

    if scale < 1:
        raise InputError(f"render scale must be >= 1, got {scale}")
    if scale > 1:
        h, w = max(1, height // scale), max(1, width // scale)
        Ks = K.clone()
        Ks[0] *= w / width
        Ks[1] *= h / height
        small_mask = None if mask is None else F.interpolate(
            mask.float()[None, None], size=(h, w), mode="area")[0, 0] > 0
        out = render_view_fast(graph, Ks, camera_to_head, h, w, code, background, cull,
                               small_mask, 1, chunk)
        up = {k: F.interpolate(v.permute(2, 0, 1)[None] if v.ndim == 3 else v[None, None],
                               size=(height, width), mode="bilinear", align_corners=False)[0]
              for k, v in out.items()}
        up = {k: v.permute(1, 2, 0) if k == "rgb" else v[0] for k, v in up.items()}
        up["samples_per_ray"] = up["samples_per_ray"] * (h * w / (height * width))
        return up
    device = camera_to_head.device
    select = torch.ones(height, width, dtype=torch.bool, device=device)
    if cull:
        bounds = projected_bounds(K, camera_to_head, _occupied_box(graph), height, width)
        select.zero_()
        if bounds is not None:
            x0, y0, x1, y1 = bounds
            select[y0:y1, x0:x1] = True
    if mask is not None:
        check_tensor("mask", mask, (height, width), finite=False)
        select &= mask.to(device=device, dtype=torch.bool)
    flat = torch.nonzero(select.reshape(-1)).squeeze(1)
    bg = torch.as_tensor(background, dtype=torch.float32, device=device)
    rgb = bg.expand(height * width, 3).clone()
    opacity = rgb.new_zeros(height * width)
    depth, spr = opacity.clone(), opacity.clone()
    if len(flat):
        pixels = torch.stack([flat % width, flat // width], dim=1)
        rays = pixel_rays(K, camera_to_head, height, width, pixels=pixels, aabb=graph.aabb)
        graph.prepare(code)
        try:
            for start in range(0, len(rays), chunk):
                sl = slice(start, start + chunk)
                batch = Rays(rays.origins[sl], rays.directions[sl], rays.near[sl], rays.far[sl])
                codes = None if code is None else code.reshape(1, -1).expand(len(batch), -1)
                part = graph.render_rays(batch, codes, training=False, background=background,
                                         early_stop_code=code)
                ids = flat[sl]
                rgb[ids], opacity[ids] = part["rgb"], part["opacity"]
                depth[ids], spr[ids] = part["depth"], part["samples_per_ray"]
        finally:
            graph.unprepare()
    return {"rgb": rgb.reshape(height, width, 3), "opacity": opacity.reshape(height, width),
            "depth": depth.reshape(height, width), "samples_per_ray": spr.reshape(height, width)}


class FrameWarpGrid(Deformer):
    """Wraps a deformer: after ``prepare(code)``, ``forward(x, None)`` interpolates the warp
    sampled at the occupied cells' vertices of ``sampler``'s grid (``forward(x, codes)`` with
    per-sample codes, e.g. training, is the wrapped deformer's own)."""

    def __init__(self, deformer: Deformer, sampler):
        from framework.training.bake import cell_vertices, lattice_points, vertex_rows

        super().__init__()
        if not hasattr(sampler, "occupied"):
            raise InputError("the warp grid needs an occupancy sampler (its occupied cells)")
        self.inner, self.rigid = deformer, deformer.rigid
        self.res = sampler.res
        self.register_buffer("aabb", sampler.aabb.clone(), persistent=False)
        vertices = cell_vertices(torch.nonzero(sampler.occupied).squeeze(1), self.res)
        self.register_buffer("index", vertex_rows(vertices, self.res, vertices.device),
                             persistent=False)
        self.register_buffer("points", lattice_points(vertices, self.aabb, self.res),
                             persistent=False)
        self.table: Optional[torch.Tensor] = None  # [V + 1, 3] canonical points, per frame

    def prepare(self, code: torch.Tensor) -> None:
        with torch.no_grad():
            self.inner.prepare(code)
            warped, _ = self.inner(self.points, None)
            self.table = torch.cat([warped.new_zeros(1, 3), warped])

    def forward(self, x: torch.Tensor, code: Optional[torch.Tensor]):
        from framework.training.bake import trilinear_corners

        if code is not None or self.table is None:
            return self.inner(x, code)
        check_tensor("warp grid x", x, (None, 3))
        rows, w = trilinear_corners(x, self.aabb, self.res, self.index)
        return torch.bmm(w[:, None, :], self.table[rows]).squeeze(1), {}


def use_warp_grid(graph) -> None:
    """Give ``graph`` a :class:`FrameWarpGrid` around its deformer (no-op when rigid)."""
    if graph.deformer.rigid or isinstance(graph.deformer, FrameWarpGrid):
        return
    from framework.core.profiling import PROFILER

    graph.deformer = FrameWarpGrid(graph.deformer, graph.sampler).to(graph.aabb.device)
    PROFILER.time_module(graph.deformer, "model.deformation")
