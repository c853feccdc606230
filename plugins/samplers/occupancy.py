"""Occupancy-grid sampler (Instant-NGP / nerfacc): march at a fixed step, skip empty cells.

A ``resolution^3`` grid over the scene AABB stores each cell's optical thickness
``sigma * dt`` (``dt`` the marching step). ``update(step, density_fn)`` refreshes it every
``update_every`` steps: all cells during warm-up, afterwards a random ``update_fraction`` of
all cells plus as many occupied ones, each at a jittered point of the cell, by decay-max
``max(0.95 prev, new)`` (a cell empties only after several looks). A cell is occupied when its
thickness exceeds ``min(threshold, mean)``. Before the first update every cell is occupied.

For a non-rigid head ``density_fn`` is the maximum over training expressions: in the head-centred
frame that union stays a thin shell around the head, so the grid remains sparse.

Sampling is vectorised over rays: each ray's ``[near, far]`` is clipped to the tightest box
around the occupied cells (rays that miss the head cost nothing), cut into
steps of ``dt`` (``cone_angle > 0``: steps grow as ``t * cone_angle`` up to one cell, for far
views), and steps whose midpoint lies in an empty cell are dropped. In evaluation, given a
``density_fn``, samples behind transmittance ``early_stop_eps`` are dropped too (they carry less
than that of the pixel's weight); the density is evaluated front to back in rounds, only on rays
still visible, so the steps behind a surface cost nothing. The grid is a buffer: ``state_dict()`` checkpoints it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Optional, Tuple

import torch

from framework.core.contracts import (DensityFn, OccupancyGrid, Rays, Sampler, Samples,
                                      check_tensor)
from framework.geometry import grid
from framework.geometry.aabb import check_aabb, clip_rays
from framework.core.io import atomic_path
from framework.core.registry import ComponentConfig, register
from framework.core.ranges import at_least, check_ranges, within
from framework.rendering.compositing import TAU_MAX, first_sample_index, transmittance

#: candidate steps handled per batch while marching (bounds the marching intermediates).
_MARCH_CHUNK = 1 << 22
#: steps per ray evaluated per round of early termination.
_TERMINATION_ROUND = 8


def _no_samples(rays: Rays) -> Samples:
    empty = rays.origins.new_zeros(0)
    return Samples(positions=rays.origins.new_zeros(0, 3), t_starts=empty, t_ends=empty.clone(),
                   ray_indices=torch.zeros(0, dtype=torch.long, device=empty.device),
                   n_rays=len(rays))


@register("sampler", "occupancy")
class OccupancySampler(Sampler, OccupancyGrid):
    """Occupancy grid over the scene box: fixed-step marching that skips empty cells. It is its
    own :class:`OccupancyGrid` (``occupancy_grid()`` returns self)."""

    @dataclass
    class Config(ComponentConfig):
        #: cells per axis; 64^3 over a head's box is ~5 mm cells, fine enough to skip the empty
        #: space around a head, and one warm-up update costs 262k density evaluations, not 2M.
        resolution: int = 64
        #: marching steps along the box diagonal: dt = diagonal / num_steps.
        num_steps: int = 256
        #: > 0: steps grow as t * cone_angle (capped at one cell); 0: fixed steps.
        cone_angle: float = 0.0
        #: training steps between grid updates.
        update_every: int = 16
        #: steps during which every update re-evaluates all cells (then a fraction of them).
        warmup_steps: int = 64
        #: each update keeps this share of a cell's previous optical thickness (EMA decay).
        decay: float = 0.95
        #: a cell is occupied when its thickness per step exceeds min(this, the mean).
        threshold: float = 0.01
        #: after warm-up: this fraction of all cells, plus as many occupied cells, per update.
        update_fraction: float = 0.25
        #: samples behind this transmittance are dropped (early termination).
        early_stop_eps: float = 1e-4
        #: random per-ray offset of the marching lattice in training.
        stratified: bool = True
        #: points per density_fn call during updates and early termination.
        chunk_size: int = 262144

        def __post_init__(self):
            check_ranges("sampler", self, resolution=at_least(1), num_steps=at_least(1),
                         update_every=at_least(1), chunk_size=at_least(1),
                         warmup_steps=at_least(0), cone_angle=at_least(0),
                         decay=within(0, 1), update_fraction=within(0, 1),
                         early_stop_eps=within(0, 1), threshold=at_least(0))

    def __init__(self, cfg: Config, aabb):
        super().__init__()
        self.cfg = cfg
        #: the step of the last grid update (None before the first): lets others follow the grid
        self.last_update_step: Optional[int] = None
        box = check_aabb(aabb).float()
        self.register_buffer("aabb", box, persistent=False)
        extent = box[3:] - box[:3]
        self.res = cfg.resolution
        self.step_size = float(extent.norm()) / cfg.num_steps
        self.cone_angle, self.early_stop_eps = cfg.cone_angle, cfg.early_stop_eps
        self.max_step = max(self.step_size, float(extent.min()) / cfg.resolution)
        cells = cfg.resolution ** 3
        self.register_buffer("thickness", torch.zeros(cells))
        self.register_buffer("occupied", torch.ones(cells, dtype=torch.bool))
        # not saved: ``occupied`` already obeys it; a training run sets it again (restrict)
        self.register_buffer("allowed", torch.ones(cells, dtype=torch.bool), persistent=False)
        # caches of occupied_box() and occupied_blocks(factor): state derived from the grid
        self._box: Optional[torch.Tensor] = None
        self._blocks: Dict[int, torch.Tensor] = {}
        self.register_load_state_dict_post_hook(lambda module, keys: module._forget_derived())

    def _forget_derived(self) -> None:
        self._box = None
        self._blocks = {}

    # --- the grid -------------------------------------------------------------------------
    @property
    def occupied_fraction(self) -> float:
        return float(self.occupied.float().mean())

    def occupancy_grid(self) -> OccupancyGrid:
        return self

    def cell_index(self, x: torch.Tensor) -> torch.Tensor:
        """Flat cell index ``[N]`` of points (clamped to the box)."""
        return grid.cell_of(x, self.aabb, self.res)

    def cell_points(self, index: torch.Tensor, jitter: bool = False) -> torch.Tensor:
        """World points ``[N, 3]`` in the given cells: centres, or uniform in the cell."""
        return grid.cell_points(index, self.aabb, self.res, jitter)

    def is_occupied(self, x: torch.Tensor) -> torch.Tensor:
        """Whether each point ``[N, 3]`` lies in an occupied cell (outside the box: False)."""
        check_tensor("is_occupied x", x, (None, 3))
        return self.occupied[self.cell_index(x)] & grid.inside(x, self.aabb)

    def occupied_cell_centers(self) -> torch.Tensor:
        """Centres ``[K, 3]`` of the occupied cells (e.g. where a deformer places its nodes)."""
        return self.cell_points(torch.nonzero(self.occupied).squeeze(1))

    def occupied_box(self) -> Optional[torch.Tensor]:
        """The tightest box ``[6]`` around the occupied cells (None when none is occupied):
        rays are marched only through it, so empty space around the head costs nothing."""
        if self._box is None or self._box.device != self.occupied.device:
            self._box = grid.cells_box(torch.nonzero(self.occupied).squeeze(1), self.aabb,
                                       self.res)
        return self._box

    def occupied_blocks(self, factor: int) -> torch.Tensor:
        if factor not in self._blocks or self._blocks[factor].device != self.occupied.device:
            self._blocks[factor] = grid.blocks_occupied(self.occupied.bool(), self.res, factor)
        return self._blocks[factor]

    def restrict(self, allowed: torch.Tensor) -> None:
        check_tensor("allowed cells", allowed, (self.res ** 3,), finite=False)
        self.allowed.copy_(allowed.to(self.allowed))
        self.occupied &= self.allowed
        self.thickness[~self.allowed] = 0.0
        self._forget_derived()

    def set_occupied(self, occupied: torch.Tensor) -> None:
        """A known occupancy ``[res^3]`` (bool): thickness 1 where occupied, 0 elsewhere."""
        check_tensor("occupancy", occupied, (self.res ** 3,), finite=False)
        self.occupied.copy_(occupied.to(self.occupied))
        self.thickness.copy_(occupied.to(self.thickness))
        self._forget_derived()

    @torch.no_grad()
    def _densities(self, density_fn: DensityFn, x: torch.Tensor) -> torch.Tensor:
        return self._query(density_fn, x)[0]

    @torch.no_grad()
    def _query(self, density_fn: DensityFn, x: torch.Tensor
               ) -> Tuple[torch.Tensor, Optional[torch.Tensor]]:
        """``density_fn`` over ``x`` in chunks: sigma ``[N]`` and, if it returns them, its
        features ``[N, F]`` (else None)."""
        sigmas, features = [], []
        for chunk in x.split(self.cfg.chunk_size):
            out = density_fn(chunk)
            sigma, feature = out if isinstance(out, tuple) else (out, None)
            check_tensor("density_fn output", sigma, (chunk.shape[0],))
            sigmas.append(sigma.to(x.dtype))
            if feature is not None:
                check_tensor("density_fn features", feature, (chunk.shape[0], None))
                features.append(feature)
        if not sigmas:
            return x.new_zeros(0), None
        return torch.cat(sigmas), (torch.cat(features) if features else None)

    @torch.no_grad()
    def update(self, step: int, density_fn: DensityFn) -> None:
        if step % self.cfg.update_every:
            return
        cells = self.thickness.shape[0]
        device = self.thickness.device
        if step < self.cfg.warmup_steps:
            index = torch.arange(cells, device=device)
        else:
            m = max(1, int(cells * self.cfg.update_fraction))
            index = torch.randint(cells, (m,), device=device)
            occupied = torch.nonzero(self.occupied).squeeze(1)
            if len(occupied):
                index = torch.cat([index, occupied[torch.randint(len(occupied), (m,),
                                                                 device=device)]])
        sigma = self._densities(density_fn, self.cell_points(index, jitter=True))
        fresh = torch.full_like(self.thickness, -1.0).scatter_reduce(
            0, index, sigma.clamp(min=0) * self.step_size, "amax")
        seen = fresh >= 0
        self.thickness[seen] = torch.maximum(self.thickness[seen] * self.cfg.decay, fresh[seen])
        threshold = min(self.cfg.threshold, float(self.thickness.mean()))
        self.occupied.copy_((self.thickness > threshold) & self.allowed)
        self._forget_derived()
        self.last_update_step = step

    # --- marching -------------------------------------------------------------------------
    def _s_of_t(self, t: torch.Tensor) -> torch.Tensor:
        """Marching coordinate: steps between samples are unit steps in ``s`` (with the cone
        angle, ``ds/dt = 1 / clamp(t c, dt, dt_max)``, integrated piecewise)."""
        c, dt, dmax = self.cfg.cone_angle, self.step_size, self.max_step
        if c == 0:
            return t / dt
        ta, tb = dt / c, dmax / c
        sa, sb = 1.0 / c, 1.0 / c + math.log(tb / ta) / c
        return torch.where(t < ta, t / dt, torch.where(
            t < tb, sa + torch.log(t.clamp(min=ta) / ta) / c, sb + (t - tb) / dmax))

    def _t_of_s(self, s: torch.Tensor) -> torch.Tensor:
        c, dt, dmax = self.cfg.cone_angle, self.step_size, self.max_step
        if c == 0:
            return s * dt
        ta, tb = dt / c, dmax / c
        sa, sb = 1.0 / c, 1.0 / c + math.log(tb / ta) / c
        return torch.where(s < sa, s * dt, torch.where(
            s < sb, ta * torch.exp(c * (s.clamp(max=sb) - sa)), tb + (s - sb) * dmax))

    def _march(self, rays: Rays, ray_ids: torch.Tensor, s0: torch.Tensor, s1: torch.Tensor,
               t0: torch.Tensor, t1: torch.Tensor,
               counts: torch.Tensor) -> Tuple[torch.Tensor, ...]:
        """All steps of the given rays, packed; keeps the ones in occupied cells."""
        ray_of = torch.repeat_interleave(torch.arange(len(ray_ids), device=s0.device), counts)
        first = torch.cumsum(counts, 0) - counts
        k = torch.arange(len(ray_of), device=s0.device) - first[ray_of]
        sa = s0[ray_of] + k
        ts = torch.maximum(self._t_of_s(sa), t0[ray_of])
        te = torch.minimum(self._t_of_s(torch.minimum(sa + 1, s1[ray_of])), t1[ray_of])
        rid = ray_ids[ray_of]
        mid = 0.5 * (ts + te)
        pos = rays.origins[rid] + rays.directions[rid] * mid[:, None]
        keep = self.occupied[self.cell_index(pos)] & (te > ts)
        return pos[keep], ts[keep], te[keep], rid[keep]

    def sample(self, rays: Rays, training: bool,
               density_fn: Optional[DensityFn] = None) -> Samples:
        rays.check()
        box = self.occupied_box()
        if box is None:  # nothing occupied: every ray shows the background
            return _no_samples(rays)
        t0, t1, hit = clip_rays(rays, box)
        ray_ids = torch.nonzero(hit).squeeze(1)
        t0, t1 = t0[ray_ids], t1[ray_ids]
        s0, s1 = self._s_of_t(t0), self._s_of_t(t1)
        if training and self.cfg.stratified:
            s0 = s0 + torch.rand_like(s0)
        counts = torch.ceil(s1 - s0).clamp(min=0).long()
        parts = []
        # split the rays so that no batch marches more than _MARCH_CHUNK steps at once
        batch = torch.div(torch.cumsum(counts, 0) - counts, _MARCH_CHUNK, rounding_mode="floor")
        for b in torch.unique(batch).tolist() if len(batch) else []:
            sel = batch == b
            parts.append(self._march(rays, ray_ids[sel], s0[sel], s1[sel], t0[sel], t1[sel],
                                     counts[sel]))
        if not parts:
            return _no_samples(rays)
        pos, ts, te, rid = (torch.cat(p) for p in zip(*parts))
        features = None
        if not training and density_fn is not None:
            keep, features = self._visible(density_fn, pos, te - ts, rid, len(rays))
            pos, ts, te, rid = pos[keep], ts[keep], te[keep], rid[keep]
            features = None if features is None else features[keep]
        return Samples(positions=pos, t_starts=ts, t_ends=te, ray_indices=rid, n_rays=len(rays),
                       features=features)

    @torch.no_grad()
    def _visible(self, density_fn: DensityFn, pos: torch.Tensor, delta: torch.Tensor,
                 rid: torch.Tensor, n_rays: int) -> Tuple[torch.Tensor, Optional[torch.Tensor]]:
        """Early ray termination, front to back: rounds of ``_TERMINATION_ROUND`` steps per ray,
        the density evaluated only on rays still above ``early_stop_eps`` transmittance, so
        the steps behind a surface are never evaluated. Returns the mask of samples to keep
        (a prefix of each ray: the packing stays valid) and, when ``density_fn`` returns
        features, those of every sample (rows of samples never evaluated are undefined; every
        kept sample was evaluated)."""
        rank = torch.arange(len(rid), device=rid.device) - first_sample_index(rid)
        rounds = torch.div(rank, _TERMINATION_ROUND, rounding_mode="floor")
        order = torch.argsort(rounds, stable=True)  # by round, then by ray and t as before
        sizes = torch.bincount(rounds).tolist() if len(rid) else []
        depth = torch.zeros(n_rays, dtype=torch.float64, device=rid.device)  # optical depth so far
        keep = torch.zeros(len(rid), dtype=torch.bool, device=rid.device)
        limit = -math.log(self.cfg.early_stop_eps) if self.cfg.early_stop_eps > 0 else math.inf
        features = None
        for index in order.split(sizes):
            index = index[depth[rid[index]] <= limit]  # rays still visible
            if not len(index):
                break  # a ray's steps are consecutive rounds: none can come back
            r = rid[index]
            sigma, feature = self._query(density_fn, pos[index])
            if feature is not None:
                if features is None:
                    features = feature.new_empty(len(rid), feature.shape[1])
                features[index] = feature
            tau = sigma * delta[index]
            keep[index[transmittance(tau, r, depth[r]) >= self.cfg.early_stop_eps]] = True
            depth.index_add_(0, r, tau.clamp(max=TAU_MAX).double())
        return keep, features

    # --- inspection -----------------------------------------------------------------------
    def export_points(self, path: "str | Path | None" = None):
        """The occupied cells' centres as a ``trimesh.PointCloud``, written to ``path`` if given."""
        import trimesh

        cloud = trimesh.PointCloud(self.occupied_cell_centers().cpu().numpy())
        if path is not None:
            with atomic_path(path) as tmp:
                cloud.export(tmp)
        return cloud

    def export_mesh(self, path: "str | Path | None" = None):
        """The occupied cells' outer surface as boxes (a ``trimesh.Trimesh``), written if asked."""
        import numpy as np
        import trimesh

        lo, hi = self.aabb[:3].cpu().numpy(), self.aabb[3:].cpu().numpy()
        cell = (hi - lo) / self.res
        transform = np.eye(4)
        transform[:3, :3] = np.diag(cell)
        transform[:3, 3] = lo + cell / 2
        grid = self.occupied.view(self.res, self.res, self.res).cpu().numpy()
        mesh = trimesh.voxel.VoxelGrid(grid, transform=transform).hollow().as_boxes()
        if path is not None:
            with atomic_path(path) as tmp:
                mesh.export(tmp)
        return mesh
