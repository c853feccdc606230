"""Dual-quaternion sparse-grid deformer: one rigid transform per deformation node, blended per point.

Instead of an MLP per sample (``offset``), a shared MLP maps (encoded node position, encoded
expression code) to one rigid transform per *active* node, and every sample's warp is the
dual-quaternion blend of its k nearest nodes. Per frame that is O(active nodes) MLP work plus an
O(N k) blend; with ``frame_state(code)`` on the live path the MLP runs once per frame, not per
sample.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, List, Optional, Sequence, Tuple

import torch

from framework.core.errors import InputError
from framework.geometry.dual_quaternion import (dq_blend, dq_from_rotation_translation,
                                                dq_transform_points, quat_rotate)
from framework.core.registry import register
from framework.core.ranges import above, at_least, box, check_ranges, one_of, optional, within
from plugins.deformers.common import (ConditionedMLP, LearnedDeformer, LearnedDeformerConfig,
                                      as_points, unique_codes)

#: How far (in node spacings) every node a point can see is guaranteed to lie in its candidate
#: block: any node outside the 2x2x2 cell corners is >= 1 spacing away along some axis, any node
#: outside the 3x3x3 block around the nearest node >= 1.5.
_REACH = {2: 1.0, 3: 1.5}


@register("deformer", "dq_grid")
class DualQuaternionGridDeformer(LearnedDeformer):
    """DQ blend of the k nearest of a regular lattice of nodes, active only where the head is.

    * Lattice: isotropic spacing ``h = longest box side / (resolution - 1)``, centred on the box.
      Until :meth:`set_active_nodes` is called every lattice node is active.
    * Node network: one MLP shared by all nodes, fed the node's position, so the active set can
      change (occupancy-grid updates) without losing or reshaping trained parameters. Rotations
      are about the node itself (``x -> R (x - g) + g + t``), so a small rotation is a local
      change. The output layer is zero: identity at initialisation.
    * Neighbours: the candidate nodes of a point are its 2x2x2 cell corners (``neighbourhood=2``)
      or the 3x3x3 block around its nearest node (``3``), found through a lattice-index -> active
      slot table; the k nearest active candidates are blended. No N x nodes distance matrix.
    * Weights: ``exp(-d^2 / 2r^2)`` shifted down by its value at the cut-off (the (k+1)-th
      candidate's distance, at most the block's reach), renormalised. The shift puts a node's
      weight at exactly zero where it drops out of the k nearest or out of the block, so the warp
      is continuous across cell faces and neighbour swaps. Points with no active node within
      reach are left unchanged (identity, no 0/0). Renormalising makes that one switch a jump:
      at the outer edge of the active region, in space the occupancy grid holds empty.
    * ``frame_state(code)`` evaluates the node network once for a frame; ``warp_with_state``
      blends those transforms. The state lives in the renderer's frame context, so it can never
      go stale on the module (training always evaluates the network from its codes).
    """

    @dataclass
    class Config(LearnedDeformerConfig):
        #: hidden units per layer of the node network (one network shared by all nodes).
        width: int = 64
        depth: int = 2
        #: lattice nodes along the box's longest side (>= 2); other sides get the same spacing
        resolution: int = 16
        #: nodes blended per point (1..neighbourhood^3)
        k: int = 8
        #: candidate block per point: 2 (cell corners, reach 1 spacing) or 3 (reach 1.5)
        neighbourhood: int = 2
        #: Gaussian width r of the blend weights, in node spacings
        radius: float = 0.5
        #: extra rings of lattice nodes activated around points given to set_active_nodes
        activation_margin: int = 1
        #: per-node rotation output: "axis_angle" (3 numbers) or "quaternion" (4, normalised)
        rotation: str = "axis_angle"
        #: head-frame box [xmin, ymin, zmin, xmax, ymax, zmax] of the part that moves (task=analyze
        #: writes it): nodes outside it are never active, and the blend is computed only for
        #: points with a node within reach; null: the whole scene box.
        region: Optional[List[float]] = None

        def __post_init__(self) -> None:
            super().__post_init__()
            check_ranges("deformer", self, resolution=at_least(2),
                         neighbourhood=one_of(tuple(_REACH)),
                         k=within(1, self.neighbourhood ** 3), radius=above(0),
                         activation_margin=at_least(0),
                         rotation=one_of(("axis_angle", "quaternion")),
                         region=optional(box()))

    def __init__(self, cfg: Config, aabb: Any, code_dim: int):
        super().__init__(cfg, aabb, code_dim)
        extent = self.box_max - self.box_min
        spacing = float(extent.max()) / (cfg.resolution - 1)
        dims = [max(cfg.neighbourhood, math.ceil(float(e) / spacing - 1e-6) + 1) for e in extent]
        self.dims: Tuple[int, int, int] = tuple(dims)
        centre = (self.box_min + self.box_max) / 2
        self.register_buffer("origin", centre - (torch.tensor(dims) - 1) * spacing / 2)
        self.register_buffer("spacing", torch.tensor(spacing))
        self.register_buffer("active", torch.ones(self.dims, dtype=torch.bool))
        self.register_buffer("_in_region", torch.ones(self.dims, dtype=torch.bool),
                             persistent=False)
        n = cfg.neighbourhood
        grid = torch.stack(torch.meshgrid(*[torch.arange(n)] * 3, indexing="ij"), -1)
        strides = torch.tensor([dims[1] * dims[2], dims[2], 1])
        self.register_buffer("_offsets", grid.reshape(-1, 3), persistent=False)
        self.register_buffer("_offset_flat", (grid.reshape(-1, 3) * strides).sum(1),
                             persistent=False)
        self.register_buffer("_strides", strides, persistent=False)
        self.register_buffer("_dims", torch.tensor(dims), persistent=False)
        self.register_buffer("_slot", torch.empty(0, dtype=torch.long), persistent=False)
        self.register_buffer("_active_index", torch.empty(0, dtype=torch.long),
                             persistent=False)
        self.mlp = ConditionedMLP(cfg, code_dim, out_dim=6 if cfg.rotation == "axis_angle" else 7)
        if cfg.region is not None:
            lo, hi = torch.tensor(cfg.region[:3]), torch.tensor(cfg.region[3:])
            cells = torch.stack(torch.meshgrid(*[torch.arange(d) for d in dims], indexing="ij"),
                                -1)
            g = self.origin + cells.to(self.origin.dtype) * self.spacing
            reach = _REACH[n] * spacing  # a node that can reach into the region counts
            self._in_region.copy_(((g >= lo - reach) & (g <= hi + reach)).all(-1))
            self.active.copy_(self._in_region)
        self._refresh_index()
        self.register_load_state_dict_post_hook(lambda module, _keys: module._refresh_index())

    # -- active nodes ------------------------------------------------------------------------

    @property
    def num_active_nodes(self) -> int:
        return int(self._active_index.numel())

    def set_active_nodes(self, where: "torch.Tensor | Sequence") -> None:
        """Choose the active nodes; trained parameters are untouched (the MLP is shared).

        ``where`` is either a bool mask of the lattice's shape ``self.dims``, or head-frame points
        ``[P, 3]`` (occupied cell centres, landmarks, mesh vertices): every node within reach of
        a point is activated, plus ``activation_margin`` rings around them. Give points about
        a node spacing apart or closer (an occupancy grid at least as fine as the lattice), or
        raise the margin: gaps wider than that stay inactive.
        """
        if isinstance(where, torch.Tensor) and where.dtype == torch.bool:
            if tuple(where.shape) != self.dims:
                raise InputError(f"dq_grid active-node mask must have the lattice's shape "
                                 f"{self.dims}, got {tuple(where.shape)}")
            mask = where.to(self.active.device)
        else:
            points = as_points(where, like=self.origin)
            flat, d2 = self._candidates(points)
            near = flat[d2 < _REACH[self.cfg.neighbourhood] ** 2]
            mask = torch.zeros(self.active.numel(), dtype=torch.bool, device=self.active.device)
            mask[near] = True
            mask = mask.reshape(self.dims)
            m = self.cfg.activation_margin
            if m:
                mask = torch.nn.functional.max_pool3d(mask[None, None].float(), 2 * m + 1,
                                                      stride=1, padding=m)[0, 0] > 0
        self.active.copy_(mask & self._in_region)
        self._refresh_index()

    def _refresh_index(self) -> None:
        """Rebuild the lattice-index -> active-slot table (-1 = inactive) from ``active``."""
        flat = self.active.flatten()
        self._active_index = flat.nonzero().flatten()
        self._slot = torch.full(flat.shape, -1, dtype=torch.long, device=flat.device)
        self._slot[self._active_index] = torch.arange(self._active_index.numel(),
                                                      device=flat.device)

    def node_positions(self) -> torch.Tensor:
        """Head-frame positions ``[A, 3]`` of the active nodes, in slot order."""
        idx = self._active_index[:, None]
        cells = idx // self._strides % self._dims
        return self.origin + cells.to(self.origin.dtype) * self.spacing

    # -- node network ------------------------------------------------------------------------

    def node_transforms(self, codes: torch.Tensor) -> torch.Tensor:
        """Unit dual quaternions ``[U, A, 8]`` of the active nodes for codes ``[U, C]``."""
        g = self.node_positions()
        first = self.mlp.embed_pos(self.to_unit(g))[None]  # [1, A, W]
        code_features = self.mlp.embed_code(codes)
        if isinstance(code_features, torch.Tensor):
            first = first + code_features[:, None]  # [U, A, W]
        out = self.mlp.head(first)
        if self.cfg.rotation == "axis_angle":
            from kornia.geometry.conversions import axis_angle_to_quaternion

            q = axis_angle_to_quaternion(out[..., :3])
        else:
            from kornia.geometry.conversions import normalize_quaternion

            q = normalize_quaternion(out[..., :4] + out.new_tensor((1.0, 0.0, 0.0, 0.0)))
        t = out[..., -3:] * self.scale
        return dq_from_rotation_translation(q, t + g - quat_rotate(q, g))

    def frame_state(self, code: torch.Tensor) -> torch.Tensor:
        """The node transforms ``[A, 8]`` for one code ``[C]``: the per-frame work."""
        self.check_code(code)
        return self.node_transforms(code.reshape(1, -1))[0]

    def on_grid_update(self, grid) -> None:
        """Nodes live only in occupied cells (and their margin)."""
        self.set_active_nodes(grid.occupied_cell_centers())

    # -- per-point blend ---------------------------------------------------------------------

    def _candidates(self, x: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """Flat lattice indices ``[N, K0]`` of each point's candidate block and the squared
        distances to them in spacings ``[N, K0]``."""
        u = (x - self.origin) / self.spacing
        n = self.cfg.neighbourhood
        v = u.detach().clamp(-1.0, float(max(self.dims)))  # no integer overflow for far points
        base = (v.floor() if n == 2 else v.round() - 1).long()
        base = torch.minimum(base.clamp_min(0), self._dims - n)
        # |f - o|^2 = |f|^2 - 2 f.o + |o|^2 for the fraction f = u - base and block offsets o:
        # one small matmul instead of an [N, K0, 3] temporary
        frac = u - base.to(u.dtype)
        offsets = self._offsets.to(u.dtype)
        d2 = frac.square().sum(1, keepdim=True) - 2 * frac @ offsets.T + offsets.square().sum(1)
        flat = (base * self._strides).sum(1, keepdim=True) + self._offset_flat
        return flat, d2.clamp_min(0)

    def neighbours(self, x: torch.Tensor, candidates: Optional[Tuple[torch.Tensor, torch.Tensor]]
                   = None) -> Tuple[torch.Tensor, torch.Tensor]:
        """Active slots ``[N, k]`` (0 where unused) and blend weights ``[N, k]`` (0 = unused);
        ``candidates``: ``_candidates(x)`` when the caller has them already."""
        flat, d2 = self._candidates(x) if candidates is None else candidates
        slot = self._slot[flat]
        d2 = torch.where(slot >= 0, d2, torch.full_like(d2, math.inf))
        cut = _REACH[self.cfg.neighbourhood] ** 2
        k = self.cfg.k
        if k < d2.shape[1]:
            d2, order = d2.topk(k + 1, dim=1, largest=False)
            cut = d2[:, k:].clamp(max=cut)
            d2, slot = d2[:, :k], slot.gather(1, order[:, :k])
        scale = -0.5 / self.cfg.radius ** 2
        weights = (torch.exp(d2 * scale) - torch.exp(torch.as_tensor(cut, dtype=d2.dtype,
                                                                     device=d2.device) * scale))
        return slot.clamp_min(0), weights.clamp_min(0)

    def warp(self, x: torch.Tensor, code: torch.Tensor) -> torch.Tensor:
        if x.shape[0] == 0 or self.num_active_nodes == 0:
            return x
        codes, which = unique_codes(code)
        return self._blend(x, self.node_transforms(codes), which)

    def warp_with_state(self, x: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """Blend the node transforms ``state [A, 8]`` (from :meth:`frame_state`) at ``x``."""
        if x.shape[0] == 0 or self.num_active_nodes == 0:
            return x
        return self._blend(x, state[None], None)

    def frame_warp(self, points: torch.Tensor) -> torch.nn.Module:
        """Fixed points' neighbours found once: a frame costs the node network and the
        blend (the web package's per-frame graph)."""
        return _FixedPointsBlend(self, points)

    def _blend(self, x: torch.Tensor, table: torch.Tensor, which: Optional[torch.Tensor]
               ) -> torch.Tensor:
        """DQ blend of the node transforms ``table [U, A, 8]`` (``which [N]``: each point's
        code, when U > 1) at ``x``. With a ``region``, only the points that have an active
        node within reach are blended (the others keep their position), so the cost follows
        the moving part, not the whole head."""
        rows, candidates = None, None
        if self.cfg.region is not None and not torch.compiler.is_compiling():
            # (exported/compiled graphs take the full path: same result, no data-dependent shape)
            flat, d2 = self._candidates(x)
            has = (self._slot[flat] >= 0).any(1)
            if not bool(has.all()):
                rows = has.nonzero().flatten()
                candidates = (flat.index_select(0, rows), d2.index_select(0, rows))
                x_all, x = x, x.index_select(0, rows)
            else:
                candidates = (flat, d2)
        slot, weights = self.neighbours(x, candidates)
        if table.shape[0] == 1:
            dq = _rows(table[0], slot)
        else:
            code_of = which if rows is None else which.index_select(0, rows)
            dq = _rows(table.flatten(0, 1), code_of[:, None] * table.shape[1] + slot)
        moved = dq_transform_points(dq_blend(dq, weights), x)
        return moved if rows is None else x_all.index_copy(0, rows, moved)


class _FixedPointsBlend(torch.nn.Module):
    """:meth:`DualQuaternionGridDeformer.frame_warp`: the neighbours and weights of fixed
    points found once (they depend on positions only), so a frame is the node network and
    the blend."""

    def __init__(self, deformer: DualQuaternionGridDeformer, points: torch.Tensor):
        super().__init__()
        self.deformer = deformer
        #: no active node: every point stays (as warp_with_state leaves it)
        self.still = deformer.num_active_nodes == 0
        slot, weights = deformer.neighbours(points.detach())
        self.register_buffer("points", points.detach().clone())
        self.register_buffer("slot", slot.to(torch.int32))
        self.register_buffer("weights", weights.detach().clone())

    def forward(self, code: torch.Tensor) -> torch.Tensor:
        if self.still:
            return self.points
        table = self.deformer.frame_state(code)
        dq = _rows(table, self.slot.long())
        return dq_transform_points(dq_blend(dq, self.weights), self.points)


def _rows(table: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``table[index]`` for a 2-D table; index_select is faster than advanced indexing on CPU."""
    return table.index_select(0, index.flatten()).view(*index.shape, table.shape[-1])
