"""The per-frame warp grid: the deformer's warp sampled once per frame, trilinear per sample.

Why: a non-rigid avatar pays for its deformer on every sample (dq_grid: the k-node blend, twice
per sample -- early termination and shading). Every sample the occupancy sampler keeps lies in
an occupied cell, so the warp is sampled at the occupied cells' vertices once per frame
(:class:`WarpLattice`, fixed for a trained avatar) and each sample interpolates its canonical
point from its cell's 8 vertices (:class:`FrameWarp`): 8 gathers instead of the blend. It
approximates a smooth warp at the grid's cell size; its cost in PSNR is measured in
``bench/realtime.py``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch

from framework.core.contracts import OccupancyGrid, check_tensor
from framework.geometry import grid


@dataclass(frozen=True)
class WarpLattice:
    """Vertices ``points [V, 3]`` of an occupancy grid's occupied cells, and the lattice
    ``index [(res+1)^3]`` mapping each to its row ``1..V`` (0: not stored)."""

    aabb: torch.Tensor
    res: int
    index: torch.Tensor
    points: torch.Tensor

    @classmethod
    def of(cls, occupancy: OccupancyGrid) -> "WarpLattice":
        vertices = grid.cell_vertices(torch.nonzero(occupancy.occupied).squeeze(1),
                                      occupancy.res)
        aabb = occupancy.aabb.clone()
        return cls(aabb, occupancy.res, grid.vertex_rows(vertices, occupancy.res, aabb.device),
                   grid.vertex_points(vertices, aabb, occupancy.res))

    def sample(self, warp: Callable[[torch.Tensor], torch.Tensor]) -> "FrameWarp":
        """One frame's warp (observed -> canonical) at the lattice's vertices."""
        warped = warp(self.points)
        return FrameWarp(self, torch.cat([warped.new_zeros(1, 3), warped]))


@dataclass(frozen=True)
class FrameWarp:
    """One frame's warp at a lattice's vertices: ``table [V + 1, 3]`` (row 0 unused)."""

    lattice: WarpLattice
    table: torch.Tensor

    def apply(self, x: torch.Tensor) -> torch.Tensor:
        """Canonical points ``[N, 3]`` of observed points in occupied cells (trilinear)."""
        check_tensor("warp grid x", x, (None, 3))
        lattice = self.lattice
        rows, w = grid.trilinear_corners(x, lattice.aabb, lattice.res, lattice.index)
        return torch.bmm(w[:, None, :], self.table[rows]).squeeze(1)
