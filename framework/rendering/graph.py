"""Assembling registered components into the avatar's render graph.

One :class:`AvatarGraph` serves both graphs: the train graph (stratified sampling, regulariser
terms, occupancy updates) and the inference graph (deterministic sampling with early termination,
a deformer prepared once per frame). The graph names no concrete plugin: it builds whatever the
config's ``encoder``, ``deformer``, ``field`` and ``sampler`` slots name.

Data's way through it: rays (+ one expression code per ray) -> sampler -> packed samples ->
deformer(x, code) -> canonical x -> field (encoder + MLP heads) -> compositor -> pixels.
"""

from __future__ import annotations

from typing import Dict, Optional

import torch
from torch import nn

from framework.core import registry
from framework.core.contracts import Rays, check_tensor
from framework.core.errors import ConfigError
from framework.core.profiling import PROFILER
from framework.rendering.compositing import composite


class AvatarGraph(nn.Module):
    """Deformer + field + sampler, built from a config for one scene box and code size."""

    def __init__(self, cfg, aabb: torch.Tensor, code_dim: int):
        super().__init__()
        self.code_dim = code_dim
        self.register_buffer("aabb", torch.as_tensor(aabb, dtype=torch.float32).reshape(6))
        pos_encoder = registry.build("encoder", cfg.encoder, where="encoder", in_dim=3)
        self.deformer = registry.build("deformer", cfg.deformer, where="deformer",
                                       aabb=self.aabb, code_dim=code_dim)
        self.field = registry.build("field", cfg.field, where="field", pos_encoder=pos_encoder,
                                    aabb=self.aabb, code_dim=code_dim)
        self.sampler = registry.build("sampler", cfg.sampler, where="sampler", aabb=self.aabb)
        PROFILER.time_module(pos_encoder, "model.encoding")
        PROFILER.time_module(self.field, "model.field")
        PROFILER.time_module(self.deformer, "model.deformation")
        self._prepared = False
        self.backend = None

    def use_radiance_backend(self, backend) -> None:
        """Evaluate ``radiance``/``density`` (and per-frame preparation) with ``backend`` -- an
        object with ``prepare(code)``, ``unprepare()``, ``radiance(x, dirs, codes) -> (sigma,
        rgb)`` and ``density(x, codes)``, e.g. ONNX Runtime (``framework/inference/onnx_export.py``) -- instead
        of the torch modules; sampler and compositor stay in torch. None: back to torch."""
        self.backend = backend

    # -- per-sample evaluation
    def canonical(self, x: torch.Tensor, codes: Optional[torch.Tensor]):
        """Observed points -> canonical points and regulariser terms (identity when rigid)."""
        if self.deformer.rigid:
            return x, {}
        return self.deformer(x, None if self._prepared else codes)

    def radiance(self, x: torch.Tensor, dirs: torch.Tensor, codes: Optional[torch.Tensor]):
        if self.backend is not None:
            return (*self.backend.radiance(x, dirs, codes), {})
        x_canonical, aux = self.canonical(x, codes)
        sigma, rgb = self.field(x_canonical, dirs, codes)
        return sigma, rgb, aux

    def density(self, x: torch.Tensor, code: Optional[torch.Tensor]) -> torch.Tensor:
        """Density at observed points under one expression code ``[C]`` (or None)."""
        codes = None if code is None else code.reshape(1, -1).expand(x.shape[0], -1)
        if self.backend is not None:
            return self.backend.density(x, codes)
        x_canonical, _ = self.canonical(x, codes)
        with PROFILER.section("model.field"):  # a method, not a forward: no hook sees it
            return self.field.density(x_canonical, codes)

    def max_density(self, code_bank: Optional[torch.Tensor]):
        """``density_fn`` for the occupancy grid: the max over a bank of expression codes ``[K, C]``
        (the thesis' maximum occupancy over all expressions). A rigid scene needs one pass."""
        code_free = self.deformer.rigid and not getattr(self.field, "density_code", False)

        def density_fn(x: torch.Tensor) -> torch.Tensor:
            if code_bank is None or code_free:  # density depends on x alone then: one pass
                return self.density(x, None if code_bank is None else code_bank[0])
            return torch.stack([self.density(x, c) for c in code_bank]).amax(dim=0)
        return density_fn

    def after_occupancy_update(self, step: int) -> None:
        """Let the deformer follow the occupancy grid: deformation nodes live only in occupied
        cells (``dq_grid``). Called every training step; cheap unless the grid just changed."""
        place = getattr(self.deformer, "set_active_nodes", None)
        cells = getattr(self.sampler, "occupied_cell_centers", None)
        if place is None or cells is None or getattr(self.sampler, "last_update_step", None) != step:
            return
        place(cells())

    # -- per-frame preparation (inference)
    def prepare(self, code: Optional[torch.Tensor]) -> None:
        """Do per-frame deformer work once (e.g. dq_grid's node network) for one code ``[C]``."""
        if self.backend is not None:
            self.backend.prepare(code)
            return
        if self.deformer.rigid or code is None:
            return
        self.deformer.prepare(code)
        self._prepared = True

    def unprepare(self) -> None:
        self._prepared = False
        if self.backend is not None:
            self.backend.unprepare()

    # -- rays to pixels
    def render_rays(self, rays: Rays, codes: Optional[torch.Tensor], training: bool,
                    background: torch.Tensor, early_stop_code: Optional[torch.Tensor] = None
                    ) -> Dict[str, torch.Tensor]:
        """Composite ``rays`` with one code per ray ``codes [R, C]`` (or None).

        Returns rgb [R,3], opacity [R], depth [R], samples per ray [R] and summed regulariser
        terms ``aux_loss`` (0 when there are none). ``early_stop_code`` lets the sampler drop
        samples behind opaque ones at inference (one frame, one code).
        """
        if codes is not None:
            check_tensor("codes", codes, (len(rays), self.code_dim))
        if training and self.backend is not None:
            raise ConfigError("the radiance backend is inference-only; train with backend=torch")
        density_fn = None
        if not training and early_stop_code is not None:
            density_fn = self._early_stop_query(early_stop_code)
        with PROFILER.section("render.raymarching"):
            samples = self.sampler.sample(rays, training=training, density_fn=density_fn)
        idx = samples.ray_indices
        sample_codes = None if codes is None else codes[idx]
        if getattr(self.field, "deferred", False) and self.backend is None:
            out, aux = self._deferred(rays, codes, samples, sample_codes, background)
        elif samples.features is not None:  # geometry from the early-termination pass
            with PROFILER.section("model.field"):
                rgb = self.field.color(samples.features[:, 1:], rays.directions[idx],
                                       sample_codes)
            aux = {}
            with PROFILER.section("render.composite"):
                out = composite(samples.features[:, 0], rgb, samples, background)
        else:
            sigma, rgb, aux = self.radiance(samples.positions, rays.directions[idx], sample_codes)
            with PROFILER.section("render.composite"):
                out = composite(sigma, rgb, samples, background)
        counts = torch.zeros(len(rays), device=rays.origins.device)
        counts.index_add_(0, idx, torch.ones_like(idx, dtype=counts.dtype))
        out["samples_per_ray"] = counts
        out["aux_loss"] = sum(aux.values()) if aux else torch.zeros((), device=counts.device)
        return out

    def _early_stop_query(self, code: torch.Tensor):
        """The sampler's ``density_fn`` for early termination under one code ``[C]``. With a
        field that splits ``geometry`` from ``color`` it also returns ``[sigma, geometry
        features]`` per sample, so the samples kept are shaded without deforming and encoding
        them a second time (the occupancy path's largest waste otherwise)."""
        if self.backend is not None or getattr(self.field, "deferred", False) or \
                not hasattr(self.field, "geometry"):
            return lambda x: self.density(x, code)

        def query(x: torch.Tensor):
            codes = code.reshape(1, -1).expand(x.shape[0], -1)
            x_canonical, _ = self.canonical(x, codes)
            with PROFILER.section("model.field"):
                sigma, geometry = self.field.geometry(x_canonical, codes)
            return sigma, torch.cat([sigma[:, None], geometry], dim=1)
        return query

    def _deferred(self, rays: Rays, codes, samples, sample_codes, background):
        """Deferred shading (a baked field): composite per-sample features like colour, then
        shade once per ray on the opacity-normalised features."""
        x_canonical, aux = self.canonical(samples.positions, sample_codes)
        with PROFILER.section("model.encoding"):
            sigma, features = self.field.lookup(x_canonical)
        with PROFILER.section("render.composite"):
            out = composite(sigma, features.new_zeros(len(sigma), 3), samples, 0.0)
            acc = features.new_zeros(len(rays), features.shape[1]).index_add_(
                0, samples.ray_indices, out["weights"][:, None] * features)
            acc = acc / out["opacity"].clamp(min=1e-6)[:, None]
        with PROFILER.section("model.field"):
            color = self.field.shade(acc, rays.directions, codes)
        bg = torch.as_tensor(background, dtype=color.dtype, device=color.device)
        out["rgb"] = out["opacity"][:, None] * color + (1.0 - out["opacity"])[:, None] * bg
        return out, aux

    @torch.no_grad()
    def render_view(self, K: torch.Tensor, camera_to_head: torch.Tensor, height: int, width: int,
                    code: Optional[torch.Tensor], background: torch.Tensor,
                    chunk: int = 16384) -> Dict[str, torch.Tensor]:
        """Render one image ``[H, W, 3]`` (+ opacity, depth, samples per ray ``[H, W]``) from a
        camera, with per-frame work (deformer preparation) done once for its code."""
        from framework.geometry.cameras import pixel_rays

        rays = pixel_rays(K, camera_to_head, height, width, aabb=self.aabb)
        self.prepare(code)
        try:
            parts = []
            for start in range(0, len(rays), chunk):
                sl = slice(start, start + chunk)
                batch = Rays(rays.origins[sl], rays.directions[sl], rays.near[sl], rays.far[sl])
                codes = None if code is None else code.reshape(1, -1).expand(len(batch), -1)
                parts.append(self.render_rays(batch, codes, training=False,
                                              background=background, early_stop_code=code))
        finally:
            self.unprepare()
        keys = ("rgb", "opacity", "depth", "samples_per_ray")
        out = {k: torch.cat([p[k] for p in parts]) for k in keys}
        out["rgb"] = out["rgb"].reshape(height, width, 3)
        for k in keys[1:]:
            out[k] = out[k].reshape(height, width)
        return out
