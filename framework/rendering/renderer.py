"""The one view renderer: every inference task renders through :meth:`Renderer.render_view`.

evaluate, render, stream, bench (and the viewer, the WebRTC table and ``bench/realtime.py``)
build a :class:`Renderer` from the shared ``inference.*`` section (``InferenceConfig``), so what
a benchmark measures is the path a user runs. Per frame: ``frame = renderer.prepare(code)``
(immutable :class:`~framework.rendering.graph.FrameContext`), then ``render_view(K,
camera_to_head, H, W, frame, mask=None)`` for each view of that frame.

The options, each an acceleration a user trades for speed (measured in ``bench/realtime.py``):

* ``cull``: rays only inside the occupied box's projection (exact: the same image);
* ``warp_grid``: the deformer's warp sampled once per frame at the occupied cells' vertices
  (framework/geometry/warp_lattice.py; an approximation at the grid's cell size);
* ``scale > 1``: render ``H/scale x W/scale`` and upsample bilinearly;
* ``mask``: a per-view pixel mask, e.g. the previous live frame's dilated opacity
  (``inference.mask_radius``, applied by the live loop);

* ``kernels=warp`` with an occupancy grid (fixed steps): a baked (deferred, sparse-grid) field
  renders through the fused marcher (framework/kernels/march.py: one thread per ray skips empty
  cells, applies the frame's warp grid, looks up the baked grid and composites with early
  termination), then shades once per ray; a per-sample field (nerf) through the same march in
  rounds -- kernels emit each live ray's next samples, the deformer and field evaluate them in
  one torch batch, a kernel composites and retires opaque rays; otherwise the graph's torch
  path, ``inference.chunk`` rays at a time.

* a splat field (``field=gaussians``) has one path, ``rasterise``: its Gaussians placed once
  per frame, then per view projected, binned into row bands and blended front to back
  (framework/rendering/splatting.py; the Warp kernels, or with ``kernels=torch`` their torch
  reference); cull, warp grid and chunking do not apply to it.

each applies where the avatar supports it (a grid-less sampler has no warp grid and culls to the
scene box; a rigid deformer needs no warp grid): :attr:`Renderer.active` says what runs, and
:meth:`Renderer.path_report` which render path runs and what each faster one lacked.
"""

from __future__ import annotations

from typing import Dict, List, NamedTuple, Optional, Sequence, Tuple

import torch
import torch.nn.functional as F

from framework.core.config import InferenceConfig
from framework.core.contracts import DeferredField, Rays, SparseGrid, check_tensor
from framework.core.errors import ConfigError
from framework.core.profiling import PROFILER
from framework.geometry.cameras import pixel_rays
from framework.geometry.warp_lattice import WarpLattice
from framework.rendering.compositing import COMPOSITORS
from framework.rendering.culling import projected_bounds
from framework.rendering.graph import AvatarGraph, FrameContext
from framework.rendering.splatting import rasterise, splatter

#: what a view render returns, each ``[H, W]`` but rgb ``[H, W, 3]``
OUTPUTS = ("rgb", "opacity", "depth", "samples_per_ray")


class ViewRequest(NamedTuple):
    """One view to render: intrinsics ``K [3, 3]``, ``camera_to_head [4, 4]``, its size, and
    an optional pixel mask ``[H, W]`` (only its pixels get rays)."""

    K: torch.Tensor
    camera_to_head: torch.Tensor
    height: int
    width: int
    mask: Optional[torch.Tensor] = None


class Renderer:
    """Views of one graph with one set of :class:`InferenceConfig` options."""

    def __init__(self, graph: AvatarGraph, background: torch.Tensor, options: InferenceConfig):
        self.graph, self.options = graph, options
        self.background = torch.as_tensor(background, dtype=torch.float32,
                                           device=graph.aabb.device)
        occupancy = graph.occupancy_grid()
        wants_warp = options.warp_grid and not graph.deformer.rigid and graph.backend is None
        self.warp_lattice = WarpLattice.of(occupancy, options.warp_grid_res) \
            if wants_warp and occupancy is not None else None
        box = occupancy.occupied_box() if occupancy is not None else None
        self.cull_box = (graph.aabb if box is None else box) if options.cull else None
        self.occupancy = occupancy
        self.compositor = COMPOSITORS[options.kernels]
        self.path, self.skipped = self._choose_path(options)
        #: the baked grid the fused marcher renders (``path == "fused_march"``)
        self.fused: Optional[SparseGrid] = self.graph.field.sparse_grid() \
            if self.path == "fused_march" else None
        self.rounds = self.path == "march_rounds"
        #: a splat field's projection and blend, by ``inference.kernels`` (``rasterise``)
        self.splatter = splatter(options.kernels) if self.path == "rasterise" else None

    def _path_needs(self, options: InferenceConfig) -> Dict[str, List[Tuple[bool, str]]]:
        """Each accelerated render path, fastest first, with what it needs: ``(holds, what is
        missing)``; the graph's torch path (``torch_chunks``) needs nothing.
        The fused marcher needs a deferred field exposing a trunc_exp sparse grid, torch modules
        (no ONNX backend) and a deformation the kernel can apply: none (rigid) or the frame's
        warp grid (the k-node blend is not in the kernel); both marches need Warp kernels and an
        occupancy grid with fixed steps (the kernels' rule)."""
        graph, field, occupancy = self.graph, self.graph.field, self.occupancy
        if graph.splatted:  # the only path of a splat field (kernels or reference blend)
            return {"rasterise": [(graph.backend is None, f"inference.backend={options.backend}"
                                   " (a splat field renders through its own rasteriser)")]}
        deferred = isinstance(field, DeferredField)
        sparse = field.sparse_grid() if deferred else None
        march = [(options.kernels == "warp", f"inference.kernels={options.kernels}"),
                 (occupancy is not None, "the sampler has no occupancy grid"),
                 (occupancy is None or occupancy.cone_angle == 0,
                  "the occupancy grid's cone_angle > 0 (the kernels march fixed steps)")]
        return {
            "fused_march": march + [
                (graph.backend is None, f"inference.backend={options.backend}"),
                (deferred, "the field shades per sample (not a baked, deferred field)"),
                (not deferred or (sparse is not None and sparse.activation == "trunc_exp"),
                 "the field exposes no trunc_exp sparse grid"),
                (graph.deformer.rigid or self.warp_lattice is not None,
                 "a non-rigid deformer without a warp grid (inference.warp_grid)")],
            "march_rounds": march + [
                (field.shading == "per_sample", "the field shades once per ray (deferred)")]}

    def _choose_path(self, options: InferenceConfig) -> Tuple[str, Dict[str, str]]:
        """The first path whose needs hold, and for each faster one what it lacked."""
        skipped = {}
        for path, needs in self._path_needs(options).items():
            missing = [why for ok, why in needs if not ok]
            if not missing:
                return path, skipped
            skipped[path] = "; ".join(missing)
        if self.graph.splatted:
            raise ConfigError(f"a splat field cannot render: {skipped['rasterise']}")
        return "torch_chunks", skipped

    def path_report(self) -> str:
        """One line: the render path taken and why each faster one was skipped."""
        why = ", ".join(f"not {path}: {reason}" for path, reason in self.skipped.items())
        return f"render path {self.path}" + (f" ({why})" if why else "")

    @property
    def active(self) -> Dict[str, object]:
        """The accelerations that run for this avatar (reported beside timings)."""
        return {"cull": self.cull_box is not None, "warp_grid": self.warp_lattice is not None,
                "scale": self.options.scale, "backend": self.options.backend,
                "path": self.path, "fused_march": self.fused is not None,
                "march_rounds": self.rounds}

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
        return self.render_views([ViewRequest(K, camera_to_head, height, width, mask)], frame)[0]

    @torch.no_grad()
    def render_views(self, views: Sequence[ViewRequest], frame: FrameContext
                     ) -> List[Dict[str, torch.Tensor]]:
        """Several views of one frame (a live frame's seats) in one pass: their rays are
        marched together (the fused path: one kernel launch for all seats, one shading call),
        so the per-launch and per-call overheads are paid once per frame, not per seat.
        Each output as :meth:`render_view`'s."""
        scale = self.options.scale
        if scale == 1:
            return self._render(views, frame)
        small = [self._downscaled(v, scale) for v in views]
        return [self._upsampled(out, v, s) for out, v, s in
                zip(self._render(small, frame), views, small)]

    @staticmethod
    def _downscaled(view: ViewRequest, scale: int) -> ViewRequest:
        h, w = max(1, view.height // scale), max(1, view.width // scale)
        Ks = view.K.clone()
        Ks[0] *= w / view.width
        Ks[1] *= h / view.height
        mask = None if view.mask is None else F.interpolate(
            view.mask.float()[None, None], size=(h, w), mode="area")[0, 0] > 0
        return ViewRequest(Ks, view.camera_to_head, h, w, mask)

    @staticmethod
    def _upsampled(out: Dict[str, torch.Tensor], view: ViewRequest, small: ViewRequest
                   ) -> Dict[str, torch.Tensor]:
        size = (view.height, view.width)
        up = {k: F.interpolate(v.permute(2, 0, 1)[None] if v.ndim == 3 else v[None, None],
                               size=size, mode="bilinear", align_corners=False)[0]
              for k, v in out.items()}
        up = {k: v.permute(1, 2, 0) if k == "rgb" else v[0] for k, v in up.items()}
        up["samples_per_ray"] = up["samples_per_ray"] * (
            small.height * small.width / (view.height * view.width))
        return up

    def _pixels(self, view: ViewRequest) -> torch.Tensor:
        """Flat ids of the pixels that get rays (culling and the mask)."""
        height, width = view.height, view.width
        device = view.camera_to_head.device
        select = torch.ones(height, width, dtype=torch.bool, device=device)
        if self.cull_box is not None:
            bounds = projected_bounds(view.K, view.camera_to_head, self.cull_box, height, width)
            select.zero_()
            if bounds is not None:
                x0, y0, x1, y1 = bounds
                select[y0:y1, x0:x1] = True
        if view.mask is not None:
            check_tensor("mask", view.mask, (height, width), finite=False)
            select &= view.mask.to(device=device, dtype=torch.bool)
        return torch.nonzero(select.reshape(-1)).squeeze(1)

    def _rasterise(self, views: Sequence[ViewRequest], frame: FrameContext
                   ) -> List[Dict[str, torch.Tensor]]:
        """A splat field's views of one frame: its Gaussians were placed once (``prepare``);
        each view projects, bins and blends them. A view's mask keeps its pixels, the rest
        show the background, as the ray paths' masks do."""
        outputs = []
        for view in views:
            out = rasterise(frame.splats, view.K, view.camera_to_head, view.height,
                            view.width, self.background, self.splatter,
                            self.graph.field.max_splats)
            out = {k: out[k] for k in OUTPUTS}
            if view.mask is not None:
                check_tensor("mask", view.mask, (view.height, view.width), finite=False)
                keep = view.mask.to(device=out["rgb"].device, dtype=torch.bool)
                out = {k: torch.where(keep[..., None] if k == "rgb" else keep, v,
                                      self.background if k == "rgb" else torch.zeros_like(v))
                       for k, v in out.items()}
            outputs.append(out)
        return outputs

    def _render(self, views: Sequence[ViewRequest], frame: FrameContext
                ) -> List[Dict[str, torch.Tensor]]:
        if self.splatter is not None:
            return self._rasterise(views, frame)
        flats, batches = [], []
        for view in views:
            flat = self._pixels(view)
            pixels = torch.stack([flat % view.width, flat // view.width], dim=1)
            flats.append(flat)
            batches.append(pixel_rays(view.K, view.camera_to_head, view.height, view.width,
                                      pixels=pixels, aabb=self.graph.aabb))
        rays = Rays(*(torch.cat([getattr(b, k) for b in batches])
                      for k in ("origins", "directions", "near", "far")))
        if not len(rays):
            traced = {}
        elif self.fused is not None:
            traced = self._march(rays, frame)
        elif self.rounds:
            traced = self._march_rounds(rays, frame)
        else:
            parts = self._chunks(rays, frame)
            traced = {k: torch.cat([part[k] for part in parts]) for k in OUTPUTS}
        outputs, start = [], 0
        for view, flat in zip(views, flats):
            n = view.height * view.width
            out = {"rgb": self.background.expand(n, 3).clone()}
            out.update({k: out["rgb"].new_zeros(n) for k in OUTPUTS[1:]})
            if len(flat):
                for k in OUTPUTS:
                    out[k][flat] = traced[k][start:start + len(flat)]
            start += len(flat)
            outputs.append({k: v.reshape(view.height, view.width, 3) if k == "rgb"
                            else v.reshape(view.height, view.width) for k, v in out.items()})
        return outputs

    def _chunks(self, rays: Rays, frame: FrameContext) -> List[Dict[str, torch.Tensor]]:
        """The graph's torch path, ``inference.chunk`` rays at a time."""
        chunk, parts = self.options.chunk, []
        for start in range(0, len(rays), chunk):
            sl = slice(start, start + chunk)
            batch = Rays(rays.origins[sl], rays.directions[sl], rays.near[sl], rays.far[sl])
            parts.append(self.graph.render_rays(batch, frame.codes(len(batch)), training=False,
                                                background=self.background, frame=frame,
                                                compositor=self.compositor))
        return parts

    def _march(self, rays: Rays, frame: FrameContext) -> Dict[str, torch.Tensor]:
        """The fused path: one kernel launch marches every ray through the baked grid (with
        the frame's warp grid), then the field shades the composited features once per ray."""
        from framework.kernels.march import march_baked

        with PROFILER.section("render.raymarching"):
            out = march_baked(rays, self.occupancy, self.fused, frame.warp)
        hit = torch.nonzero(out.samples > 0).squeeze(1)
        rgb = self.background.expand(len(rays), 3).clone()
        if len(hit):
            with PROFILER.section("model.field"):
                alpha = out.opacity[hit]
                color = self.graph.field.shade(out.features[hit] / alpha.clamp(min=1e-6)[:, None],
                                               rays.directions[hit], frame.codes(len(hit)))
            rgb[hit] = alpha[:, None] * color + (1.0 - alpha)[:, None] * self.background
        return {"rgb": rgb, "opacity": out.opacity, "depth": out.depth,
                "samples_per_ray": out.samples.to(rgb.dtype)}

    def _march_rounds(self, rays: Rays, frame: FrameContext) -> Dict[str, torch.Tensor]:
        """A per-sample field through the march in rounds: the kernels place and composite the
        samples, the graph's ``radiance`` (deformer + field, or the ONNX backend) evaluates
        each round's samples in one batch."""
        from framework.kernels.march import march_rounds

        graph = self.graph

        def field_fn(x: torch.Tensor, ray_ids: torch.Tensor):
            sigma, rgb, _ = graph.radiance(x, rays.directions[ray_ids], frame.codes(len(x)),
                                           frame)
            return sigma, rgb

        with PROFILER.section("render.raymarching"):
            out = march_rounds(rays, self.occupancy, field_fn, 3)
        rgb = out.features + (1.0 - out.opacity)[:, None] * self.background
        return {"rgb": rgb, "opacity": out.opacity, "depth": out.depth,
                "samples_per_ray": out.samples.to(rgb.dtype)}
