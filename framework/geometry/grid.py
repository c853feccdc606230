"""One regular grid over a box: cells, their vertex lattice, and trilinear lookups.

The occupancy sampler, the baked field, the per-frame warp grid and space carving all index the
same kind of grid, so its arithmetic lives here once. Conventions (every user relies on them):

* a ``res^3`` grid of cells over ``aabb [6]`` (``lo, hi``); cell ``(i, j, k)`` has the flat id
  ``(i * res + j) * res + k`` (x-major, as ``torch.reshape(res, res, res)`` reads it);
* its ``(res + 1)^3`` vertex lattice, flat ids ``(i * n + j) * n + k`` with ``n = res + 1``;
* a sparse table over the lattice is an ``index [(res+1)^3]`` int32 mapping a vertex to its
  row, row 0 being the shared "empty" row of every vertex that is not stored.
"""

from __future__ import annotations

from typing import Optional, Tuple

import torch
import torch.nn.functional as F

#: the 8 corner offsets of a cell, in the order trilinear weights are returned.
CORNERS = torch.tensor([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)])


def flat_id(ijk: torch.Tensor, n: int) -> torch.Tensor:
    """Flat ids ``[...]`` of integer coordinates ``ijk [..., 3]`` on an ``n^3`` lattice."""
    return (ijk[..., 0] * n + ijk[..., 1]) * n + ijk[..., 2]


def unflat(ids: torch.Tensor, n: int) -> torch.Tensor:
    """Integer coordinates ``[N, 3]`` of flat ids on an ``n^3`` lattice (inverse of flat_id)."""
    return torch.stack([ids // n ** 2, (ids // n) % n, ids % n], dim=1)


def _bounds(aabb: torch.Tensor, like: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    return aabb[:3].to(like), aabb[3:].to(like)


def cell_of(x: torch.Tensor, aabb: torch.Tensor, res: int) -> torch.Tensor:
    """Flat cell id ``[N]`` of points ``[N, 3]``; points outside the box are clamped onto it."""
    lo, hi = _bounds(aabb, x)
    ijk = ((x - lo) / (hi - lo) * res).floor().long().clamp(0, res - 1)
    return flat_id(ijk, res)


def inside(x: torch.Tensor, aabb: torch.Tensor) -> torch.Tensor:
    """Whether each point ``[N, 3]`` lies in the closed box."""
    lo, hi = _bounds(aabb, x)
    return ((x >= lo) & (x <= hi)).all(dim=1)


def cell_points(cells: torch.Tensor, aabb: torch.Tensor, res: int, jitter: bool = False,
                dtype: Optional[torch.dtype] = None) -> torch.Tensor:
    """Points ``[N, 3]`` in the given cells: their centres, or uniform in each cell."""
    dtype = dtype or aabb.dtype
    ijk = unflat(cells, res).to(dtype)
    ijk = ijk + (torch.rand_like(ijk) if jitter else 0.5)
    lo, hi = aabb[:3].to(dtype), aabb[3:].to(dtype)
    return lo + ijk / res * (hi - lo)


def cells_box(cells: torch.Tensor, aabb: torch.Tensor, res: int) -> Optional[torch.Tensor]:
    """The tightest box ``[6]`` around the given cells; None when there are none."""
    if len(cells) == 0:
        return None
    ijk = unflat(cells, res)
    lo, hi = aabb[:3], aabb[3:]
    size = (hi - lo) / res
    return torch.cat([lo + ijk.amin(0) * size, lo + (ijk.amax(0) + 1) * size])


def cell_corners(cells: torch.Tensor, res: int) -> torch.Tensor:
    """Flat lattice ids ``[K, 8]`` of each given cell's corner vertices (corner ``4i + 2j + k``)."""
    return flat_id(unflat(cells, res)[:, None, :] + CORNERS.to(cells.device), res + 1)


def cell_vertices(cells: torch.Tensor, res: int) -> torch.Tensor:
    """Flat lattice ids (sorted, unique) of the 8 corner vertices of the given cells."""
    return torch.unique(cell_corners(cells, res))


def blocks_occupied(occupied: torch.Tensor, res: int, factor: int) -> torch.Tensor:
    """Occupancy ``[(res / factor)^3]`` of the blocks of ``factor^3`` cells of a ``res^3``
    grid ``occupied`` (a block is occupied when any of its cells is)."""
    cells = occupied.reshape(1, 1, res, res, res).float()
    return F.max_pool3d(cells, factor).reshape(-1) > 0


def vertex_points(vertices: torch.Tensor, aabb: torch.Tensor, res: int) -> torch.Tensor:
    """Points ``[N, 3]`` of flat lattice vertex ids."""
    lo, hi = aabb[:3], aabb[3:]
    return lo + unflat(vertices, res + 1).to(lo.dtype) / res * (hi - lo)


def vertex_rows(vertices: torch.Tensor, res: int, device=None) -> torch.Tensor:
    """``index [(res+1)^3]`` int32: vertex ``vertices[i]`` -> table row ``i + 1``, others 0."""
    index = torch.zeros((res + 1) ** 3, dtype=torch.int32, device=device)
    index[vertices.to(index.device)] = torch.arange(1, len(vertices) + 1, dtype=torch.int32,
                                                    device=index.device)
    return index


def trilinear_corners(x: torch.Tensor, aabb: torch.Tensor, res: int, index: torch.Tensor
                      ) -> Tuple[torch.Tensor, torch.Tensor]:
    """Table rows ``[N, 8]`` (via ``index``) of each point's cell vertices and the trilinear
    weights ``[N, 8]`` (they sum to 1); points outside the box are clamped onto it."""
    lo, hi = _bounds(aabb, x)
    u = ((x - lo) / (hi - lo) * res).clamp(0, res)
    cell = u.floor().clamp(max=res - 1)
    f = u - cell
    corners = CORNERS.to(x.device)
    rows = index[flat_id(cell.long()[:, None, :] + corners, res + 1)].long()
    w = torch.where(corners.bool(), f[:, None, :], 1 - f[:, None, :]).prod(dim=2)
    return rows, w
