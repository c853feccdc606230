"""What a splat field starts from (:class:`~framework.core.contracts.SplatEvidence`): the
masks' visual hull, the photographed colour at a point, and the clip's face mesh.

The hull (framework/geometry/carving.py) is where free Gaussians may start: nothing outside
it was ever seen in front of the background, nor in front of the fitted face surface. A
point's colour is the mean over a few train frames that see it inside their mask (the first
guess a splat's SH starts from; training refines it). The mesh is MediaPipe's canonical triangles with the face model's vertices for a
normalised code, ``base + code . basis`` -- the same surface the face-surface prior ray-casts
(framework/training/face_prior.py); a face model on another layout (the synthetic head's 56
landmarks) gets the Delaunay triangulation of its landmarks seen from the front.
"""

from __future__ import annotations

from typing import Dict, Optional

import numpy as np
import torch

from framework.core.contracts import SplatEvidence
from framework.geometry import grid
from framework.geometry.carving import carve, project_cells

#: the hull's cells per side
HULL_RESOLUTION = 64
#: train frames a point's colour is averaged over (spread over the clip)
COLOR_FRAMES = 8


def splat_evidence(dataset, train: Dict[str, torch.Tensor], code_mean: torch.Tensor,
                   code_std: torch.Tensor, tolerance: float,
                   face_depth: Optional[np.ndarray] = None) -> SplatEvidence:
    """The evidence of ``dataset``'s train split, whose tensors the trainer already holds
    (``train``: ``Dataset.tensors("train")``); codes are normalised by ``code_mean`` and
    ``code_std`` (the checkpoint's expression normalisation). ``face_depth [F, H, W]``: each
    train frame's distance to its fitted face surface (framework/training/face_prior.py),
    computed here when None and the face model has a mesh; space nearer than it by more than
    ``tolerance`` (m, the face prior's) was seen empty."""
    from framework.data.face_model import FaceModel
    from framework.data.landmarks.mediapipe import packaged_face_triangles
    from framework.training.face_prior import MESH_LAYOUT, face_depth_maps

    box = torch.as_tensor(dataset.scene_aabb, dtype=torch.float64)
    hull = carve(dataset, HULL_RESOLUTION)
    if face_depth is None:
        face_depth = face_depth_maps(dataset)
    if face_depth is not None:
        hull &= ~in_front_of_face(train, face_depth, box, tolerance)
    # the hull's surface: cells with an empty neighbour (what a camera can see of it)
    empty = (~hull).float()[None, None]
    outside = torch.nn.functional.max_pool3d(empty, 3, 1, 1)[0, 0] > 0
    cells = torch.nonzero(hull.reshape(-1)).squeeze(1)
    points = grid.cell_points(cells, box, HULL_RESOLUTION).float()
    cell = float((box[3:] - box[:3]).max()) / HULL_RESOLUTION
    evidence = SplatEvidence(points=points, surface=outside.reshape(-1)[cells],
                             cell_size=cell, color_at=_photographed(train))
    if dataset.face_model_path is None:
        return evidence
    model = FaceModel.load(dataset.face_model_path)
    triangles = np.asarray(packaged_face_triangles(), np.int64) \
        if model.layout == MESH_LAYOUT else landmark_triangles(model.identity_shape())
    if not len(triangles):
        return evidence
    n_vertices = int(triangles.max()) + 1
    mean, std = code_mean.double().numpy(), code_std.double().numpy()
    base = model.shape(mean)[:n_vertices]
    basis = model.expression_basis[:, :n_vertices] * std[:, None, None]
    evidence.mesh_base = torch.from_numpy(base).float()
    evidence.mesh_basis = torch.from_numpy(basis).float()
    evidence.triangles = torch.from_numpy(triangles)
    return evidence


def landmark_triangles(landmarks: np.ndarray, max_edge: float = 2.5) -> np.ndarray:
    """``[T, 3]`` a mesh over a landmark layout that has none (the synthetic head's 56
    points): the Delaunay triangulation of the frontal (x, y) projection, without triangles
    whose longest edge exceeds ``max_edge`` times the median edge (the hull's slivers)."""
    from scipy.spatial import Delaunay

    if len(landmarks) < 3:
        return np.zeros((0, 3), np.int64)
    triangles = Delaunay(landmarks[:, :2]).simplices.astype(np.int64)
    corners = landmarks[triangles]
    edges = np.linalg.norm(corners - np.roll(corners, 1, axis=1), axis=2).max(1)
    return triangles[edges <= max_edge * np.median(edges)]


def in_front_of_face(train: Dict[str, torch.Tensor], face_depth: np.ndarray,
                     box: torch.Tensor, tolerance: float) -> torch.Tensor:
    """``[R, R, R]`` hull cells some train camera saw the fitted face *through* (nearer than
    the face surface at their pixel by more than ``tolerance``): empty space, which the masks
    alone cannot carve from a frontal clip (its hull is a prism along the view)."""
    centres = grid.cell_points(torch.arange(HULL_RESOLUTION ** 3), box, HULL_RESOLUTION)
    depth = torch.from_numpy(face_depth).double()
    empty = torch.zeros(len(centres), dtype=torch.bool)
    for c2h, K, D in zip(train["cameras"].double().cpu(), train["intrinsics"].double().cpu(),
                         depth):
        row, col, in_frame = project_cells(centres, c2h, K, *D.shape)
        surface = D[row, col]
        distance = (centres - c2h[:3, 3]).norm(dim=1)
        empty |= in_frame & torch.isfinite(surface) & (distance < surface - tolerance)
    return empty.reshape((HULL_RESOLUTION,) * 3)


def _photographed(train: Dict[str, torch.Tensor]):
    """``color_at(points [Q, 3]) -> [Q, 3]``: the mean colour of the train frames that see
    each point inside their mask (mid grey where none does). Occlusion is ignored on purpose:
    a z-buffer of the hull's surface (so the back of the head would not take the face's
    colour) scored 1.4 dB lower on the synthetic head's novel views at 1500 steps."""
    n = len(train["images"])
    chosen = torch.from_numpy(np.unique(np.linspace(0, n - 1, min(COLOR_FRAMES, n)).round()
                                        .astype(np.int64)))
    images, masks, cameras, intrinsics = (train[k].cpu()[chosen].float() for k in
                                          ("images", "masks", "cameras", "intrinsics"))
    H, W = masks.shape[1:]

    def color_at(points: torch.Tensor) -> torch.Tensor:
        points = points.float().cpu()
        total = torch.zeros(len(points), 3)
        weight = torch.zeros(len(points))
        for image, mask, c2h, K in zip(images, masks, cameras, intrinsics):
            v, u, inside = project_cells(points, c2h, K, H, W)
            w = inside.float() * mask[v, u]
            total += w[:, None] * image[v, u]
            weight += w
        grey = torch.full_like(total, 0.5)
        return torch.where(weight[:, None] > 0, total / weight.clamp(min=1e-6)[:, None], grey)
    return color_at
