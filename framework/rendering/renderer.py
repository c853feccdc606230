"""The one view renderer: every inference task renders through :meth:`Renderer.render_view`.

evaluate, render, stream, bench (and the viewer, the WebRTC table and ``bench/realtime.py``)
build a :class:`Renderer` from the shared ``inference.*`` section (``InferenceConfig``), so what
a benchmark measures is the path a user runs. Per frame: ``frame = renderer.prepare(code)``
(immutable :class:`~framework.rendering.graph.FrameContext`), then ``render_view(K,
camera_to_head, H, W, frame, mask=None)`` for each view of that frame.

The options, each an acceleration a user trades for speed (measured in ``bench/realtime.py``):

* ``cull``: rays only inside the occupied box's projection (exact: the same image);
* ``warp_grid``: the deformer's warp sampled once per frame at the occupied cells' vertices
  (framework/rendering/warp_grid.py; an approximation at the grid's cell size);
* ``scale > 1``: render ``H/scale x W/scale`` and upsample bilinearly;
* ``mask``: a per-view pixel mask, e.g. the previous live frame's dilated opacity
  (``inference.mask_radius``, applied by the live loop);

each applies where the avatar supports it (a grid-less sampler has no warp grid and culls to the
scene box; a rigid deformer needs no warp grid): :attr:`Renderer.active` says what runs.
"""

from __future__ import annotations

from typing import Dict, Optional

import torch
import torch.nn.functional as F

from framework.core.config import InferenceConfig
from framework.core.contracts import Rays, check_tensor
from framework.geometry.cameras import pixel_rays
from framework.rendering.culling import projected_bounds
from framework.rendering.graph import AvatarGraph, FrameContext
from framework.rendering.warp_grid import WarpLattice

#: what a view render returns, each ``[H, W]`` but rgb ``[H, W, 3]``
OUTPUTS = ("rgb", "opacity", "depth", "samples_per_ray")


class Renderer:
    """Views of one graph with one set of :class:`InferenceConfig` options."""

    def __init__(self, graph: AvatarGraph, background: torch.Tensor, options: InferenceConfig):
        self.graph, self.options = graph, options
        self.background = torch.as_tensor(background, dtype=torch.float32,
                                           device=graph.aabb.device)
        occupancy = graph.sampler.occupancy_grid()
        wants_warp = options.warp_grid and not graph.deformer.rigid and graph.backend is None
        self.warp_lattice = WarpLattice.of(occupancy) if wants_warp and occupancy is not None \
            else None
        box = occupancy.occupied_box() if occupancy is not None else None
        self.cull_box = (graph.aabb if box is None else box) if options.cull else None

    @property
    def active(self) -> Dict[str, object]:
        """The accelerations that run for this avatar (reported beside timings)."""
        return {"cull": self.cull_box is not None, "warp_grid": self.warp_lattice is not None,
                "scale": self.options.scale, "backend": self.options.backend}

    def prepare(self, code: Optional[torch.Tensor]) -> FrameContext:
        """The frame context for one normalised code ``[C]`` (None for a code-free model)."""
        return self.graph.prepare(code, self.warp_lattice)

    @torch.no_grad()
    def render_view(self, K: torch.Tensor, camera_to_head: torch.Tensor, height: int,
                    width: int, frame: FrameContext, mask: Optional[torch.Tensor] = None
                    ) -> Dict[str, torch.Tensor]:
        """One view: rgb ``[H, W, 3]``, opacity, depth and samples per ray ``[H, W]``. With
        ``scale > 1`` ``samples_per_ray`` is per output pixel, so its mean stays the samples
        spent per pixel of the view."""
        scale = self.options.scale
        if scale == 1:
            return self._render(K, camera_to_head, height, width, frame, mask)
        h, w = max(1, height // scale), max(1, width // scale)
        Ks = K.clone()
        Ks[0] *= w / width
        Ks[1] *= h / height
        small_mask = None if mask is None else F.interpolate(
            mask.float()[None, None], size=(h, w), mode="area")[0, 0] > 0
        out = self._render(Ks, camera_to_head, h, w, frame, small_mask)
        up = {k: F.interpolate(v.permute(2, 0, 1)[None] if v.ndim == 3 else v[None, None],
                               size=(height, width), mode="bilinear", align_corners=False)[0]
              for k, v in out.items()}
        up = {k: v.permute(1, 2, 0) if k == "rgb" else v[0] for k, v in up.items()}
        up["samples_per_ray"] = up["samples_per_ray"] * (h * w / (height * width))
        return up

    def _pixels(self, K, camera_to_head, height: int, width: int,
                mask: Optional[torch.Tensor]) -> torch.Tensor:
        """Flat ids of the pixels that get rays (culling and the mask)."""
        device = camera_to_head.device
        select = torch.ones(height, width, dtype=torch.bool, device=device)
        if self.cull_box is not None:
            bounds = projected_bounds(K, camera_to_head, self.cull_box, height, width)
            select.zero_()
            if bounds is not None:
                x0, y0, x1, y1 = bounds
                select[y0:y1, x0:x1] = True
        if mask is not None:
            check_tensor("mask", mask, (height, width), finite=False)
            select &= mask.to(device=device, dtype=torch.bool)
        return torch.nonzero(select.reshape(-1)).squeeze(1)

    def _render(self, K, camera_to_head, height: int, width: int, frame: FrameContext,
                mask: Optional[torch.Tensor]) -> Dict[str, torch.Tensor]:
        flat = self._pixels(K, camera_to_head, height, width, mask)
        n = height * width
        rgb = self.background.expand(n, 3).clone()
        opacity = rgb.new_zeros(n)
        depth, spr = opacity.clone(), opacity.clone()
        if len(flat):
            pixels = torch.stack([flat % width, flat // width], dim=1)
            rays = pixel_rays(K, camera_to_head, height, width, pixels=pixels,
                              aabb=self.graph.aabb)
            chunk = self.options.chunk
            for start in range(0, len(rays), chunk):
                sl = slice(start, start + chunk)
                batch = Rays(rays.origins[sl], rays.directions[sl], rays.near[sl], rays.far[sl])
                part = self.graph.render_rays(batch, frame.codes(len(batch)), training=False,
                                              background=self.background, frame=frame)
                ids = flat[sl]
                rgb[ids], opacity[ids] = part["rgb"], part["opacity"]
                depth[ids], spr[ids] = part["depth"], part["samples_per_ray"]
        return {"rgb": rgb.reshape(height, width, 3), "opacity": opacity.reshape(height, width),
                "depth": depth.reshape(height, width),
                "samples_per_ray": spr.reshape(height, width)}
