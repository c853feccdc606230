"""The per-frame warp grid: the deformer's warp sampled once per frame on a lattice, trilinear
per sample.

Why: a non-rigid avatar pays for its deformer on every sample (dq_grid: the k-node blend, twice
per sample -- early termination and shading). The warp is smooth at the scale of the deformer's
own nodes (dq_grid: a 16-node lattice), so it is sampled once per frame at the vertices of a
lattice of ``res`` cells per side over the occupancy grid's box -- only the lattice cells that
hold an occupied occupancy cell, since every sample the marcher keeps lies in one
(:class:`WarpLattice`, fixed for a trained avatar) -- and each sample interpolates its canonical
point from its lattice cell's 8 vertices (:class:`FrameWarp`): 8 gathers instead of the blend.
A coarser lattice costs fewer deformer evaluations per frame and more approximation; both are
measured in ``bench/realtime.py`` (``inference.warp_grid_res``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional

import torch

from framework.core.contracts import OccupancyGrid, check_tensor
from framework.geometry import grid


def lattice_cells(occupied: torch.Tensor, res: int, lattice_res: int) -> torch.Tensor:
    """Flat ids of the cells of a ``lattice_res`` lattice (same box) that overlap an occupied
    cell of the ``res`` grid ``occupied [res^3]``: a fine cell spans at most two lattice cells
    per axis when ``lattice_res <= res``, so its first and last lattice cell per axis cover it
    (with exact integer arithmetic: no point of an occupied cell falls outside)."""
    ijk = grid.unflat(torch.nonzero(occupied).squeeze(1), res)
    first = ijk * lattice_res // res
    last = ((ijk + 1) * lattice_res - 1) // res
    ends = torch.stack([first, last])  # [2, K, 3]
    corners = grid.CORNERS.to(ijk.device)  # [8, 3] of 0/1: first or last per axis
    cells = torch.stack([ends[corners[:, a], :, a] for a in range(3)], dim=-1)  # [8, K, 3]
    return torch.unique(grid.flat_id(cells.reshape(-1, 3), lattice_res))


@dataclass(frozen=True)
class WarpLattice:
    """Vertices ``points [V, 3]`` of the lattice cells (``res`` per side over ``aabb``) that
    hold occupied cells, and ``index [(res+1)^3]`` mapping each vertex to its row ``1..V``
    (0: not stored)."""

    aabb: torch.Tensor
    res: int
    index: torch.Tensor
    points: torch.Tensor

    @classmethod
    def of(cls, occupancy: OccupancyGrid, res: Optional[int] = None) -> "WarpLattice":
        """The lattice for an occupancy grid; ``res`` None or >= the grid's: the grid's own."""
        res = occupancy.res if res is None else min(int(res), occupancy.res)
        cells = lattice_cells(occupancy.occupied, occupancy.res, res)
        vertices = grid.cell_vertices(cells, res)
        aabb = occupancy.aabb.clone()
        return cls(aabb, res, grid.vertex_rows(vertices, res, aabb.device),
                   grid.vertex_points(vertices, aabb, res))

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
