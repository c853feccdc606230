"""The one grid module (framework/geometry/grid.py): index round trips, cell points in their
cells, trilinear weights (partition of unity, exact for affine functions), faces and corners."""

import torch

from framework.geometry import grid

AABB = torch.tensor([-0.2, -0.1, 0.0, 0.2, 0.3, 0.5])


def test_flat_ids_round_trip_and_follow_reshape_order():
    res = 5
    ijk = torch.stack(torch.meshgrid(*[torch.arange(res)] * 3, indexing="ij"), -1).reshape(-1, 3)
    ids = grid.flat_id(ijk, res)
    assert torch.equal(ids, torch.arange(res ** 3))  # x-major: what reshape(res, res, res) reads
    assert torch.equal(grid.unflat(ids, res), ijk)


def test_cell_points_lie_in_their_cells_and_clamping_at_the_faces():
    res = 7
    cells = torch.arange(res ** 3)
    for jitter in (False, True):
        torch.manual_seed(0)
        points = grid.cell_points(cells, AABB, res, jitter=jitter)
        assert torch.equal(grid.cell_of(points, AABB, res), cells)
    corners = torch.stack([AABB[:3], AABB[3:]])  # the box's own corners: first and last cell
    assert grid.cell_of(corners, AABB, res).tolist() == [0, res ** 3 - 1]
    outside = torch.tensor([[10.0, 10.0, 10.0]])
    assert grid.cell_of(outside, AABB, res).item() == res ** 3 - 1
    assert not grid.inside(outside, AABB).item() and grid.inside(corners, AABB).all()


def test_cells_box_and_vertices():
    res = 4
    cells = grid.flat_id(torch.tensor([[1, 2, 0], [2, 2, 3]]), res)
    box = grid.cells_box(cells, AABB, res)
    size = (AABB[3:] - AABB[:3]) / res
    torch.testing.assert_close(box[:3], AABB[:3] + torch.tensor([1.0, 2.0, 0.0]) * size)
    torch.testing.assert_close(box[3:], AABB[:3] + torch.tensor([3.0, 3.0, 4.0]) * size)
    assert grid.cells_box(cells[:0], AABB, res) is None
    one = grid.cell_vertices(cells[:1], res)
    assert len(one) == 8  # a cell's 8 corners, unique and sorted
    assert torch.equal(one, torch.sort(one).values)
    two = grid.cell_vertices(grid.flat_id(torch.tensor([[0, 0, 0], [1, 0, 0]]), res), res)
    assert len(two) == 12  # neighbours share a face of 4 vertices


def test_trilinear_weights_are_a_partition_of_unity_and_exact_for_affine_functions():
    res = 6
    vertices = torch.arange((res + 1) ** 3)
    index = grid.vertex_rows(vertices, res)
    table = grid.vertex_points(vertices, AABB, res)  # storing x itself: an affine function
    g = torch.Generator().manual_seed(1)
    x = AABB[:3] + torch.rand(400, 3, generator=g) * (AABB[3:] - AABB[:3])
    x = torch.cat([x, AABB[None, :3], AABB[None, 3:]])  # the corners of the box too
    rows, w = grid.trilinear_corners(x, AABB, res, index)
    torch.testing.assert_close(w.sum(1), torch.ones(len(x)))
    assert (w >= 0).all()
    table = torch.cat([table.new_zeros(1, 3), table])
    torch.testing.assert_close((w[:, :, None] * table[rows]).sum(1), x, atol=1e-6, rtol=0)


def test_unstored_vertices_map_to_row_zero():
    res = 3
    index = grid.vertex_rows(torch.tensor([0, 5]), res)
    assert index[0] == 1 and index[5] == 2 and int((index > 0).sum()) == 2
