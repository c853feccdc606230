"""Assembling registered components into the avatar's render graph.

One :class:`AvatarGraph` serves both graphs: the train graph (stratified sampling, regulariser
terms, occupancy updates) and the inference graph (deterministic sampling with early termination,
per-frame work done once in :meth:`AvatarGraph.prepare`). The graph names no concrete plugin: it
builds whatever the config's ``encoder``, ``deformer``, ``field`` and ``sampler`` slots name,
and branches only on what the components declare (framework/core/contracts.py): the field's
``shading`` and whether it is a :class:`SplitField`, the sampler's ``occupancy_grid()``, the
deformer's ``rigid``.

Data's way through it: rays (+ one expression code per ray) -> sampler -> packed samples ->
deformer(x, code) -> canonical x -> field (encoder + MLP heads) -> compositor -> pixels.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any, Dict, List, Optional

import torch
from torch import nn
from torch.overrides import TorchFunctionMode

from framework.core import registry
from framework.core.contracts import (SHADINGS, DeferredField, OccupancyGrid, RadianceBackend,
                                      Rays, SplatField, Splats, SplitField, check_tensor)
from framework.core.errors import ConfigError
from framework.core.profiling import PROFILER
from framework.rendering.compositing import Compositor
from framework.geometry.warp_lattice import FrameWarp, WarpLattice


@dataclass(frozen=True)
class FrameContext:
    """Everything per frame an inference render needs, made once by :meth:`AvatarGraph.prepare`
    and passed to every render call of the frame (never stored on a module, so two frames or
    two threads cannot see each other's state).

    ``code [C]`` (None when the model has no code), the deformer's ``frame_state`` (None when
    it has none or is rigid), the frame's sampled warp grid (None unless asked for), and the
    radiance backend's per-frame state (None without a backend); a splat field's Gaussians
    for the frame, placed and deformed once (None for other fields).
    """

    code: Optional[torch.Tensor]
    deformer_state: Optional[torch.Tensor] = None
    warp: Optional[FrameWarp] = None
    backend_state: Any = None
    splats: Optional[Splats] = None

    def codes(self, n: int) -> Optional[torch.Tensor]:
        """The frame's code for ``n`` rays or samples ``[n, C]`` (a view, no copy)."""
        return None if self.code is None else self.code.reshape(1, -1).expand(n, -1)


class AvatarGraph(nn.Module):
    """Deformer + field + sampler, built from a config for one scene box and code size."""

    def __init__(self, cfg, aabb: torch.Tensor, code_dim: int):
        super().__init__()
        self.code_dim = code_dim
        self.register_buffer("aabb", torch.as_tensor(aabb, dtype=torch.float32).reshape(6))
        # a field declares whether it samples points (uses_encoder / uses_sampler): the slots it
        # does not use are not built (their config stays in the checkpoint's model config)
        field_config = registry.resolve_config("field", cfg.field, where="field")
        field_cls = registry.get("field", field_config.name).cls
        pos_encoder = registry.build("encoder", cfg.encoder, where="encoder", in_dim=3) \
            if field_cls.uses_encoder else None
        self.deformer = registry.build("deformer", cfg.deformer, where="deformer",
                                       aabb=self.aabb, code_dim=code_dim)
        self.field = registry.build("field", field_config, where="field",
                                    pos_encoder=pos_encoder, aabb=self.aabb, code_dim=code_dim)
        self.sampler = registry.build("sampler", cfg.sampler, where="sampler", aabb=self.aabb) \
            if field_cls.uses_sampler else None
        self._check_capabilities()
        if pos_encoder is not None:
            PROFILER.time_module(pos_encoder, "model.encoding")
        PROFILER.time_module(self.field, "model.field")
        PROFILER.time_module(self.deformer, "model.deformation")
        self.backend: Optional[RadianceBackend] = None
        #: (points, Deformer.frame_warp(points)) of a splat field's free means (_fixed_warp)
        self._fixed_points_warp: Optional[tuple] = None

    def _check_capabilities(self) -> None:
        """What the components declare must be consistent; one line naming what is missing."""
        field = self.field
        if field.shading not in SHADINGS:
            raise ConfigError(f"field '{type(field).__name__}' declares shading "
                              f"'{field.shading}'; the graph shades {', '.join(SHADINGS)}")
        if field.shading == "deferred" and not isinstance(field, DeferredField):
            raise ConfigError(f"field '{type(field).__name__}' declares deferred shading but is "
                              "not a DeferredField (lookup + shade)")
        if (field.shading == "splat") != isinstance(field, SplatField):
            raise ConfigError(f"field '{type(field).__name__}': splat shading and the "
                              "SplatField contract (splats + initialise) go together")

    @property
    def splatted(self) -> bool:
        """Whether the field is rasterised (a :class:`SplatField`) instead of sampled."""
        return isinstance(self.field, SplatField)

    def occupancy_grid(self) -> Optional[OccupancyGrid]:
        """The sampler's occupancy grid; None without one (or without a sampler)."""
        return None if self.sampler is None else self.sampler.occupancy_grid()

    def param_groups(self, lr: float) -> List[Dict[str, Any]]:
        """The optimiser's groups: a splat field's own per-parameter rates, everything else
        at ``lr``."""
        if not self.splatted:
            return [{"params": list(self.parameters())}]
        own = {id(p) for p in self.field.parameters()}
        rest = [p for p in self.parameters() if id(p) not in own]
        return self.field.param_groups() + ([{"params": rest, "lr": lr}] if rest else [])

    def splats(self, code: Optional[torch.Tensor], frame: Optional[FrameContext] = None):
        """A splat field's Gaussians for one normalised code ``[C]`` (None without codes), the
        free ones moved by the deformer; and the deformer's regulariser terms (training)."""
        aux: Dict[str, torch.Tensor] = {}
        if self.deformer.rigid:
            return self.field.splats(code, None), aux
        if code is not None and not torch.is_grad_enabled():  # a frame to draw, not to train
            return self.field.splats(code, lambda x: self._fixed_warp(x)(code)), aux

        def deform(x: torch.Tensor) -> torch.Tensor:
            codes = None if code is None else code.reshape(1, -1).expand(len(x), -1)
            moved, terms = self.canonical(x, codes, frame)
            aux.update(terms)
            return moved
        return self.field.splats(code, deform), aux

    def _fixed_warp(self, points: torch.Tensor) -> nn.Module:
        """``Deformer.frame_warp`` of ``points`` (a splat field's free means), made once while
        they stay the same: every frame moves the same points, so their per-point work
        (dq_grid's neighbours) is done once, as in the web package's graph. A splat graph has
        no occupancy grid, so the deformer's nodes never move under it."""
        cached = self._fixed_points_warp
        if cached is None or cached[0].shape != points.shape or \
                not torch.equal(cached[0], points):
            cached = self._fixed_points_warp = (points.clone(), self.deformer.frame_warp(points))
        return cached[1]

    def use_radiance_backend(self, backend: Optional[RadianceBackend]) -> None:
        """Evaluate ``radiance``/``density`` (and per-frame preparation) with ``backend``, e.g.
        ONNX Runtime (``framework/inference/onnx_export.py``), instead of the torch modules;
        sampler and compositor stay in torch, and shading is per sample. None: back to torch."""
        self.backend = backend

    # -- per-sample evaluation
    def canonical(self, x: torch.Tensor, codes: Optional[torch.Tensor],
                  frame: Optional[FrameContext] = None):
        """Observed points -> canonical points and regulariser terms (identity when rigid)."""
        if self.deformer.rigid:
            return x, {}
        if frame is not None and frame.warp is not None:
            return frame.warp.apply(x), {}
        if frame is not None and frame.deformer_state is not None:
            return self.deformer.warp_with_state(x, frame.deformer_state), {}
        return self.deformer(x, codes)

    def radiance(self, x: torch.Tensor, dirs: torch.Tensor, codes: Optional[torch.Tensor],
                 frame: Optional[FrameContext] = None):
        if self.backend is not None:
            return (*self.backend.radiance(x, dirs, codes, frame.backend_state), {})
        x_canonical, aux = self.canonical(x, codes, frame)
        sigma, rgb = self.field(x_canonical, dirs, codes)
        return sigma, rgb, aux

    def density(self, x: torch.Tensor, code: Optional[torch.Tensor],
                frame: Optional[FrameContext] = None) -> torch.Tensor:
        """Density at observed points under one expression code ``[C]`` (or None)."""
        codes = None if code is None else code.reshape(1, -1).expand(x.shape[0], -1)
        if self.backend is not None:
            return self.backend.density(x, codes, None if frame is None else frame.backend_state)
        x_canonical, _ = self.canonical(x, codes, frame)
        with PROFILER.section("model.field"):  # a method, not a forward: no hook sees it
            return self.field.density(x_canonical, codes)

    def max_density(self, code_bank: Optional[torch.Tensor]):
        """``density_fn`` for the occupancy grid: the max over a bank of expression codes ``[K, C]``
        (the thesis' maximum occupancy over all expressions). A rigid scene needs one pass."""
        code_free = self.deformer.rigid and not self.field.density_depends_on_code

        def density_fn(x: torch.Tensor) -> torch.Tensor:
            if code_bank is None or code_free:  # density depends on x alone then: one pass
                return self.density(x, None if code_bank is None else code_bank[0])
            return torch.stack([self.density(x, c) for c in code_bank]).amax(dim=0)
        return density_fn

    def after_occupancy_update(self, step: int) -> None:
        """Let the deformer follow the occupancy grid (``Deformer.on_grid_update``) when it
        changed at this step. Called every training step; cheap unless the grid just changed."""
        occupancy = self.occupancy_grid()
        if occupancy is not None and occupancy.last_update_step == step:
            self.deformer.on_grid_update(occupancy)

    # -- per-frame preparation (inference)
    @torch.no_grad()
    def prepare(self, code: Optional[torch.Tensor],
                warp_lattice: Optional[WarpLattice] = None) -> FrameContext:
        """The frame's context for one code ``[C]`` (None without codes): the deformer's (or the
        backend's) per-frame work done once, and with ``warp_lattice`` the frame's warp grid."""
        if code is not None:
            check_tensor("frame code", code, (self.code_dim,))
        elif self.code_dim:
            raise ConfigError(f"this avatar needs an expression code [{self.code_dim}]")
        if self.backend is not None:
            return FrameContext(code, backend_state=self.backend.frame_state(code))
        if self.splatted:
            with PROFILER.section("model.deformation"):
                return FrameContext(code, splats=self.splats(code)[0])
        if self.deformer.rigid or code is None:
            return FrameContext(code)
        state = self.deformer.frame_state(code)
        frame = FrameContext(code, deformer_state=state)
        if warp_lattice is None:
            return frame
        with PROFILER.section("model.deformation"):
            warp = warp_lattice.sample(
                lambda x: self.canonical(x, frame.codes(len(x)), frame)[0])
        return FrameContext(code, deformer_state=state, warp=warp)

    # -- rays to pixels
    def render_rays(self, rays: Rays, codes: Optional[torch.Tensor], training: bool,
                    background: torch.Tensor, frame: Optional[FrameContext] = None, *,
                    compositor: Compositor) -> Dict[str, torch.Tensor]:
        """Composite ``rays`` with one code per ray ``codes [R, C]`` (or None).

        Returns rgb [R,3], opacity [R], depth [R], samples per ray [R], the per-sample
        ``weights``, ``sample_t_start``, ``sample_t_end`` and ``sample_ray`` [M], and summed
        regulariser terms ``aux_loss`` (0 when there are none). At inference ``frame`` (one frame, one
        code) supplies the per-frame work and lets the sampler drop samples behind opaque ones.
        ``compositor``: the one the caller chose when it was built (the ``Trainer`` from
        ``train.kernels``, the ``Renderer`` from ``inference.kernels``; ``COMPOSITORS``): a
        required argument, so no path falls back to a default the config did not choose.
        """
        if codes is not None:
            check_tensor("codes", codes, (len(rays), self.code_dim))
        if training and (self.backend is not None or frame is not None):
            raise ConfigError("training renders with the torch modules and per-ray codes "
                              "(no radiance backend, no frame context)")
        density_fn = None if frame is None else self._early_stop_query(frame)
        with PROFILER.section("render.raymarching"):
            samples = self.sampler.sample(rays, training=training, density_fn=density_fn)
        # intervals carry no gradient: a camera being refined (refiner=) learns through the
        # sample positions and directions, as NeRF camera optimisers do
        samples = replace(samples, t_starts=samples.t_starts.detach(),
                          t_ends=samples.t_ends.detach())
        idx = samples.ray_indices
        sample_codes = None if codes is None else codes[idx]
        if self.field.shading == "deferred" and self.backend is None:
            out, aux = self._deferred(rays, codes, samples, sample_codes, background, frame,
                                      compositor)
        elif samples.features is not None:  # geometry from the early-termination pass
            with PROFILER.section("model.field"):
                rgb = self.field.color(samples.features[:, 1:], rays.directions[idx],
                                       sample_codes)
            aux = {}
            with PROFILER.section("render.composite"):
                out = compositor(samples.features[:, 0], rgb, samples, background)
        else:
            sigma, rgb, aux = self.radiance(samples.positions, rays.directions[idx],
                                            sample_codes, frame)
            with PROFILER.section("render.composite"):
                out = compositor(sigma, rgb, samples, background)
        counts = torch.zeros(len(rays), device=rays.origins.device)
        counts.index_add_(0, idx, torch.ones_like(idx, dtype=counts.dtype))
        out["samples_per_ray"] = counts
        # per sample, for losses on the weights' distribution along each ray
        out["sample_t_start"], out["sample_t_end"] = samples.t_starts, samples.t_ends
        out["sample_ray"] = idx
        out["aux_loss"] = sum(aux.values()) if aux else torch.zeros((), device=counts.device)
        return out

    def _early_stop_query(self, frame: FrameContext):
        """The sampler's ``density_fn`` for early termination in one frame. With a
        :class:`SplitField` it also returns ``[sigma, geometry features]`` per sample, so the
        samples kept are shaded without deforming and encoding them a second time (the
        occupancy path's largest waste otherwise)."""
        if self.backend is not None or self.field.shading == "deferred" or \
                not isinstance(self.field, SplitField):
            return lambda x: self.density(x, frame.code, frame)

        def query(x: torch.Tensor):
            codes = frame.codes(x.shape[0])
            x_canonical, _ = self.canonical(x, codes, frame)
            with PROFILER.section("model.field"):
                sigma, geometry = self.field.geometry(x_canonical, codes)
            return sigma, torch.cat([sigma[:, None], geometry], dim=1)
        return query

    def _deferred(self, rays: Rays, codes, samples, sample_codes, background, frame,
                  compositor: Compositor):
        """Deferred shading (a baked field): composite per-sample features like colour, then
        shade once per ray on the opacity-normalised features."""
        x_canonical, aux = self.canonical(samples.positions, sample_codes, frame)
        with PROFILER.section("model.encoding"):
            sigma, features = self.field.lookup(x_canonical)
        with PROFILER.section("render.composite"):
            out = compositor(sigma, features.new_zeros(len(sigma), 3), samples, 0.0)
            acc = features.new_zeros(len(rays), features.shape[1]).index_add_(
                0, samples.ray_indices, out["weights"][:, None] * features)
            acc = acc / out["opacity"].clamp(min=1e-6)[:, None]
        with PROFILER.section("model.field"):
            color = self.field.shade(acc, rays.directions, codes)
        bg = torch.as_tensor(background, dtype=color.dtype, device=color.device)
        out["rgb"] = out["opacity"][:, None] * color + (1.0 - out["opacity"])[:, None] * bg
        return out, aux


# ------------------------------------------------------------------ sizing before building

#: tensors of more elements than this are made on the meta device by :func:`planned_graph`
_PLANNED_REAL_MAX = 2 ** 16
_FACTORIES = {torch.empty, torch.zeros, torch.ones, torch.full, torch.rand, torch.randn,
              torch.randint, torch.arange, torch.linspace, torch.eye}


class _LargeOnMeta(TorchFunctionMode):
    """Factory calls that make a large tensor make it on the meta device (shape, no memory);
    small ones (a scene box, index tables) stay real, so components can read their values."""

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func in _FACTORIES and kwargs.get("device") is None:
            shaped = func(*args, **{**kwargs, "device": "meta"})
            if shaped.numel() > _PLANNED_REAL_MAX:
                return shaped
        return func(*args, **kwargs)


def planned_graph(cfg, aabb: torch.Tensor, code_dim: int) -> Optional[AvatarGraph]:
    """The graph ``cfg`` builds, its large tensors shapes without memory: what its parameters
    and buffers will take, and whether a state dict fits it, before a byte is allocated (a
    2^30-row hash table is otherwise a raw allocation error, or minutes of swapping).

    None when a component's construction needs the values of a large tensor (the meta device
    has none): the caller then learns the sizes only by building. Config errors propagate.
    """
    try:
        with _LargeOnMeta():
            return AvatarGraph(cfg, aabb, code_dim)
    except (NotImplementedError, RuntimeError):
        return None


def graph_bytes(graph: nn.Module) -> Dict[str, int]:
    """Bytes of a graph's ``parameters`` and ``buffers`` (meta tensors counted by shape)."""
    def size(tensors):
        return sum(t.numel() * t.element_size() for t in tensors)
    return {"parameters": size(graph.parameters()), "buffers": size(graph.buffers())}
