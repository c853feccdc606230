"""Pinhole cameras in Roundtable's one convention (OpenCV axes, pixel centres at +0.5).

See ``docs/capture.md``. Every function takes numpy arrays or torch tensors; the matrix helpers
return the kind they were given (numpy in, numpy out), ``pixel_rays`` returns torch ``Rays`` on
the inputs' device and dtype. The OpenCV -> OpenGL axis flip lives here and nowhere else.
"""

from __future__ import annotations

import math
from typing import List, Sequence, Tuple

import numpy as np
import torch

from framework.core.config import RenderConfig
from framework.core.contracts import Rays
from framework.core.errors import InputError
from framework.geometry.aabb import check_aabb, ray_aabb
from framework.geometry.arrays import check_shape, same_kind, tensor

#: "up" in the head frame (y points down, as in the OpenCV camera frame).
HEAD_UP = (0.0, -1.0, 0.0)


def intrinsics_from_fov(fov_deg: float, width: int, height: int) -> np.ndarray:
    """K for a centred pinhole camera with horizontal field of view ``fov_deg`` (square pixels)."""
    if not 0.0 < fov_deg < 180.0:
        raise InputError(f"field of view {fov_deg} deg: must be in (0, 180)")
    if width <= 0 or height <= 0:
        raise InputError(f"image size {width}x{height}: must be positive")
    f = 0.5 * width / math.tan(math.radians(fov_deg) / 2.0)
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


def crop_intrinsics(K, x0: float, y0: float):
    """Intrinsics of the crop whose top-left corner is pixel coordinate ``(x0, y0)``."""
    Kt = tensor(K)
    check_shape("K", Kt, (3, 3))
    out = Kt.clone()
    out[..., 0, 2] -= x0
    out[..., 1, 2] -= y0
    return same_kind(out, K)


def resize_intrinsics(K, sx: float, sy: float):
    """Intrinsics after scaling the image by ``sx`` (width) and ``sy`` (height); exact with
    pixel centres at +0.5 (the convention ``cv2.resize`` samples with)."""
    if not (sx > 0 and sy > 0):
        raise InputError(f"resize factors ({sx}, {sy}) must be positive")
    Kt = tensor(K)
    check_shape("K", Kt, (3, 3))
    out = Kt.clone()
    out[..., 0, :] *= sx
    out[..., 1, :] *= sy
    return same_kind(out, K)


def opencv_to_opengl(camera_to_world):
    """Flip a camera pose between OpenCV (y down, z forward) and OpenGL (y up, z backward)
    camera axes. Its own inverse, so it also converts OpenGL poses back."""
    T = tensor(camera_to_world)
    check_shape("camera_to_world", T, (4, 4))
    flip = torch.tensor([1.0, -1.0, -1.0, 1.0], dtype=T.dtype, device=T.device)
    return same_kind(T * flip, camera_to_world)  # scales columns: T @ diag(flip)


def project_points(K, head_to_camera, points):
    """Project head-frame ``points [..., N, 3]`` to pixels: ``(uv [..., N, 2], depth [..., N])``.

    Points behind the camera (depth <= 0) get NaN pixel coordinates rather than a mirrored,
    plausible-looking position.
    """
    P = tensor(points)
    check_shape("points", P, (3,))
    Kt, T = tensor(K, P), tensor(head_to_camera, P)
    check_shape("K", Kt, (3, 3))
    check_shape("head_to_camera", T, (4, 4))
    cam = P @ T[..., :3, :3].transpose(-1, -2) + T[..., None, :3, 3]
    depth = cam[..., 2]
    pix = cam @ Kt.transpose(-1, -2)
    safe = torch.where(depth > 0, depth, torch.full_like(depth, float("nan")))
    uv = pix[..., :2] / safe[..., None]
    return same_kind(uv, points), same_kind(depth, points)


def look_at(eye, target, up: Sequence[float] = HEAD_UP):
    """``camera_to_head`` of a camera at ``eye`` looking at ``target``, image-up along ``up``."""
    e = tensor(eye)
    t, u = tensor(target, e), tensor(up, e)
    for name, v in (("eye", e), ("target", t), ("up", u)):
        check_shape(name, v, (3,))
    forward = t - e
    norm = forward.norm(dim=-1, keepdim=True)
    if (norm < 1e-12).any():
        raise InputError("look_at: eye and target coincide; the viewing direction is undefined")
    z = forward / norm
    x = torch.cross(z, u.expand_as(z), dim=-1)
    xn = x.norm(dim=-1, keepdim=True)
    if (xn < 1e-9).any():
        raise InputError("look_at: the viewing direction is parallel to 'up'; pick another up")
    x = x / xn
    y = torch.cross(z, x, dim=-1)
    T = torch.zeros(e.shape[:-1] + (4, 4), dtype=e.dtype, device=e.device)
    T[..., :3, 0], T[..., :3, 1], T[..., :3, 2], T[..., :3, 3] = x, y, z, e
    T[..., 3, 3] = 1.0
    return same_kind(T, eye)


def round_table_seats(n_seats: int, radius: float, height: float, fov: float,
                      image_size: Tuple[int, int]) -> List[Tuple[np.ndarray, np.ndarray]]:
    """Cameras ``(K, camera_to_head)`` of the other ``n_seats - 1`` seats of a round table.

    The subject sits at seat 0 at the table's edge, facing its centre ``(0, 0, -radius)``;
    every seat looks at the head centre. ``height`` is the viewers' eye height above it
    (metres); ``fov`` is horizontal (degrees); ``image_size`` is ``(H, W)``. Entry ``i`` is
    seat ``i + 1``. No defaults: the one table is ``render.*``'s (:func:`table_seats`).
    """
    if n_seats < 2:
        raise InputError(f"round_table_seats: n_seats={n_seats}; a table needs at least 2 seats")
    if not radius > 0:
        raise InputError(f"round_table_seats: radius={radius} must be positive")
    H, W = image_size
    K = intrinsics_from_fov(fov, W, H)
    seats = []
    for k in range(1, n_seats):
        a = 2.0 * math.pi * k / n_seats
        eye = np.array([radius * math.sin(a), -height, -radius + radius * math.cos(a)])
        seats.append((K.copy(), look_at(eye, np.zeros(3))))
    return seats


def table_seats(render: RenderConfig, size: int, n_seats: int = 0
                ) -> List[Tuple[np.ndarray, np.ndarray]]:
    """The other seats of ``render.*``'s table (seats, radius, height, fov) in ``size``-pixel
    square views: the one table every path draws (video tracks, the page, bench, evaluation,
    seat scores), so none can disagree. ``n_seats`` grows it past ``render.seats`` (a page
    whose participants outnumber them)."""
    return round_table_seats(max(render.seats, n_seats), render.table_radius,
                             render.seat_height, render.fov, (size, size))


def pixel_rays(K, camera_to_head, height: int, width: int, pixels=None, aabb=None,
               near: float = 0.05, far: float = 3.0) -> Rays:
    """Rays through pixel centres, in the head frame.

    ``pixels [R, 2]`` are integer pixel indices ``(column, row)``; None takes every pixel in
    row-major order. ``K [3,3]`` and ``camera_to_head [4,4]`` may also be per-ray ``[R,3,3]``,
    ``[R,4,4]`` (a batch mixing frames). ``near/far`` come from ``aabb`` when given, else the
    constants.
    """
    T = tensor(camera_to_head)
    Kt = tensor(K, T)
    check_shape("camera_to_head", T, (4, 4))
    check_shape("K", Kt, (3, 3))
    if pixels is None:
        rows, cols = torch.meshgrid(torch.arange(height, device=T.device),
                                    torch.arange(width, device=T.device), indexing="ij")
        pix = torch.stack([cols.reshape(-1), rows.reshape(-1)], dim=-1).to(T.dtype)
    else:
        pix = tensor(pixels).to(device=T.device, dtype=T.dtype)
        if pix.ndim != 2 or pix.shape[1] != 2:
            raise InputError(f"pixels: expected shape [R, 2] (column, row), got {list(pix.shape)}")
    if T.ndim == 3 and T.shape[0] != pix.shape[0] or Kt.ndim == 3 and Kt.shape[0] != pix.shape[0]:
        raise InputError(f"per-ray cameras need one matrix per pixel: {pix.shape[0]} pixels, "
                         f"camera_to_head {list(T.shape)}, K {list(Kt.shape)}")
    homog = torch.cat([pix + 0.5, torch.ones_like(pix[:, :1])], dim=-1)  # [R, 3]
    cam_dirs = torch.linalg.solve(Kt, homog.unsqueeze(-1)).squeeze(-1) if Kt.ndim == 3 \
        else homog @ torch.linalg.inv(Kt).transpose(0, 1)
    R, t = T[..., :3, :3], T[..., :3, 3]
    dirs = (R @ cam_dirs.unsqueeze(-1)).squeeze(-1) if R.ndim == 3 else cam_dirs @ R.T
    dirs = dirs / dirs.norm(dim=-1, keepdim=True)
    origins = t.expand_as(dirs) if t.ndim == 1 else t
    origins = origins.contiguous()
    if aabb is not None:
        return rays_in_box(origins, dirs, aabb)
    return Rays(origins=origins, directions=dirs, near=torch.full_like(dirs[:, 0], near),
                far=torch.full_like(dirs[:, 0], far))


def rays_in_box(origins: torch.Tensor, dirs: torch.Tensor, aabb) -> Rays:
    """Rays with ``near/far`` clipped to the box ``aabb [6]`` (a miss: near == far)."""
    t_enter, t_exit = ray_aabb(origins, dirs, check_aabb(aabb).to(dirs))
    n = t_enter.clamp_min(0.0)
    return Rays(origins=origins, directions=dirs, near=n, far=torch.maximum(t_exit, n))


def camera_angles(camera_to_head: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Yaw and pitch (degrees) of camera centres ``[..., 4, 4]`` about the head frame's
    origin: 0/0 is a frontal camera, pitch > 0 a camera above the head (head y is down)."""
    c = np.asarray(camera_to_head, np.float64)[..., :3, 3]
    yaw = np.degrees(np.arctan2(c[..., 0], -c[..., 2]))
    pitch = np.degrees(np.arctan2(-c[..., 1], np.hypot(c[..., 0], c[..., 2])))
    return yaw, pitch
