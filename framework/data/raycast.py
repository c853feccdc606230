"""Ground-truth rendering of a vertex-coloured triangle mesh by ray casting (trimesh + Embree).

The rays are exactly the ones the NeRF is trained with (``framework.geometry.cameras.pixel_rays``:
one ray per pixel centre), so a synthetic image and the model's render of it are pixel-aligned
by construction. Colours are interpolated barycentrically from the vertices (Gouraud); the
shading is baked into the vertex colours by the caller.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence, Tuple

import numpy as np

from framework.core.errors import InputError
from framework.geometry.cameras import pixel_rays


@dataclass
class ColouredMesh:
    """Triangles with one RGB colour in [0, 1] per vertex.

    Frames that share a ``static_key`` have the same geometry in their first ``static_faces``
    faces (and in the vertices those use), so a :class:`Raycaster` builds that part's BVH once:
    Embree's scene build, not the ray queries, dominates the cost of a deforming head.
    """

    vertices: np.ndarray  # [V, 3] head frame, metres
    faces: np.ndarray  # [T, 3] int
    colours: np.ndarray  # [V, 3]
    static_faces: int = 0
    static_key: object = None


def intersector(vertices: np.ndarray, faces: np.ndarray):
    import trimesh

    return trimesh.Trimesh(vertices, faces, process=False, validate=False).ray


class Raycaster:
    """First-hit ray queries on mesh frames (Embree through trimesh when ``embreex`` is
    installed), reusing the BVH of the static part between frames, and that of the last
    frame's dynamic part between queries on the same frame (render, then visibility)."""

    def __init__(self):
        self._static_key: object = None
        self._static = None
        self._dynamic_of: object = None  # the frame mesh whose dynamic BVH is cached
        self._dynamic = None

    def first_hits(self, mesh: ColouredMesh, origins: np.ndarray, directions: np.ndarray
                   ) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(ray_index [H], face_index [H], location [H, 3])`` of the nearest hit of each ray
        that hits."""
        groups = []
        n_static = mesh.static_faces if mesh.static_key is not None else 0
        if n_static:
            if self._static_key is not mesh.static_key:
                self._static_key = mesh.static_key
                self._static = intersector(mesh.vertices, mesh.faces[:n_static])
            groups.append((0, self._static))
        if n_static < len(mesh.faces):
            if self._dynamic_of is not mesh:
                self._dynamic_of = mesh
                self._dynamic = intersector(mesh.vertices, mesh.faces[n_static:])
            groups.append((n_static, self._dynamic))
        best = np.full(len(origins), np.inf)
        face = np.full(len(origins), -1)
        where = np.zeros((len(origins), 3))
        for offset, ray in groups:
            tri, idx, loc = ray.intersects_id(origins, directions, multiple_hits=False,
                                              return_locations=True)
            t = np.einsum("ij,ij->i", loc - origins[idx], directions[idx])
            closer = t < best[idx]
            idx, tri, loc, t = idx[closer], tri[closer], loc[closer], t[closer]
            best[idx], face[idx], where[idx] = t, tri + offset, loc
        hit = np.nonzero(face >= 0)[0]
        return hit, face[hit], where[hit]


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (zero-area faces contribute nothing)."""
    tri = vertices[faces]
    face_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # length = 2 * area
    normals = np.zeros_like(vertices)
    for k in range(3):
        for axis in range(3):
            normals[:, axis] += np.bincount(faces[:, k], weights=face_n[:, axis],
                                            minlength=len(vertices))
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return normals / np.maximum(length, 1e-20)


def _covered_pixels(mesh: ColouredMesh, K: np.ndarray, camera_to_head: np.ndarray, H: int,
                    W: int) -> np.ndarray:
    """``[R, 2]`` (column, row) of the pixels inside the mesh's projected bounding rectangle:
    rays outside it cannot hit, and skipping them makes a head render several times cheaper.
    Every pixel when part of the mesh is behind the camera (the rectangle is then unbounded)."""
    from framework.geometry.rigid import invert_rigid, transform_points

    cam = transform_points(invert_rigid(np.asarray(camera_to_head, np.float64)), mesh.vertices)
    if (cam[:, 2] <= 1e-6).any():
        c0, r0, c1, r1 = 0, 0, W, H
    else:
        uv = cam[:, :2] / cam[:, 2:] @ np.asarray(K, np.float64)[:2, :2].T \
            + np.asarray(K, np.float64)[:2, 2]
        c0, r0 = np.clip(np.floor(uv.min(0)).astype(int) - 1, 0, [W, H])
        c1, r1 = np.clip(np.ceil(uv.max(0)).astype(int) + 1, 0, [W, H])
    rows, cols = np.mgrid[r0:r1, c0:c1]
    return np.stack([cols.reshape(-1), rows.reshape(-1)], axis=-1)


def render_mesh(mesh: ColouredMesh, K: np.ndarray, camera_to_head: np.ndarray,
           size: Tuple[int, int], background: Sequence[float],
           raycaster: "Raycaster | None" = None) -> Tuple[np.ndarray, np.ndarray]:
    """Render ``(rgb [H, W, 3] uint8, mask [H, W] bool)``; the mask is "a ray hit the mesh"."""
    from trimesh.triangles import points_to_barycentric

    H, W = size
    if H <= 0 or W <= 0:
        raise InputError(f"render size {size}: must be positive (H, W)")
    pixels = _covered_pixels(mesh, K, camera_to_head, H, W)
    rays = pixel_rays(np.asarray(K, np.float64), np.asarray(camera_to_head, np.float64), H, W,
                      pixels=pixels)
    origins, dirs = rays.origins.numpy(), rays.directions.numpy()
    ray_pixel = pixels[:, 1] * W + pixels[:, 0]
    raycaster = raycaster if raycaster is not None else Raycaster()
    ray_idx, tri_idx, locations = raycaster.first_hits(mesh, origins, dirs)
    image = np.empty((H * W, 3))
    image[:] = np.asarray(background, dtype=np.float64)
    mask = np.zeros(H * W, dtype=bool)
    if len(ray_idx):
        corners = mesh.faces[tri_idx]
        bary = points_to_barycentric(mesh.vertices[corners], locations)
        bary = np.clip(np.nan_to_num(bary, nan=1.0 / 3.0), 0.0, 1.0)
        bary /= bary.sum(1, keepdims=True)
        image[ray_pixel[ray_idx]] = np.einsum("rk,rkc->rc", bary, mesh.colours[corners])
        mask[ray_pixel[ray_idx]] = True
    rgb = np.clip(np.round(image * 255.0), 0, 255).astype(np.uint8).reshape(H, W, 3)
    return rgb, mask.reshape(H, W)


def visible(mesh: ColouredMesh, eye: np.ndarray, points: np.ndarray,
            raycaster: "Raycaster | None" = None, tolerance: float = 2e-3) -> np.ndarray:
    """``[N]`` bool: is each point the first surface seen from ``eye`` (within ``tolerance`` m)?"""
    raycaster = raycaster if raycaster is not None else Raycaster()
    offsets = points - eye[None]
    dist = np.linalg.norm(offsets, axis=1)
    dirs = offsets / dist[:, None]
    origins = np.repeat(eye[None], len(points), axis=0)
    ray_idx, _, locations = raycaster.first_hits(mesh, origins, dirs)
    first = np.full(len(points), np.inf)
    first[ray_idx] = np.linalg.norm(locations - eye[None], axis=1)
    return first >= dist - tolerance
