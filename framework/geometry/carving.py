"""Space carving: the head's visual hull in the head frame, from a dataset's masks and cameras.

A voxel of a ``resolution^3`` grid over the scene box is kept when its centre projects inside the
foreground mask in (nearly) every training view that sees it (``1 - tolerance`` of them): the
visual hull, an upper bound of what the head occupies (concavities and, for a clip seen over a
narrow range of angles, the depth direction are not carved). Masks are dilated by each view's
projected voxel radius first, so a voxel the head only partly fills is never carved away.

``task=analyze`` uses it to say how much an occupancy grid saves; ``task=bench`` to give an
untrained graph the occupancy a trained one would have. Indexing: framework/geometry/grid.py, as
the occupancy sampler's.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from framework.core.errors import ConfigError, InputError
from framework.geometry import grid


def project_cells(points: torch.Tensor, camera_to_head: torch.Tensor, K: torch.Tensor,
                  height: int, width: int):
    """The pixel (``row``, ``col`` ``[N]``, clamped into the view) each head-frame point
    projects to, and ``in_frame [N]``: in front of the camera and inside the view."""
    R, t = camera_to_head[:3, :3], camera_to_head[:3, 3]
    p = (points - t) @ R  # head -> camera: R^T (x - t)
    z = p[:, 2]
    front = z > 1e-6
    zs = torch.where(front, z, torch.ones_like(z))
    u = K[0, 0] * p[:, 0] / zs + K[0, 2]
    v = K[1, 1] * p[:, 1] / zs + K[1, 2]
    in_frame = front & (u >= 0) & (u < width) & (v >= 0) & (v < height)
    return v.clamp(0, height - 1).long(), u.clamp(0, width - 1).long(), in_frame


def carve(dataset, resolution: int = 64, split: str = "train", tolerance: float = 0.05,
          min_views: int = 1) -> torch.Tensor:
    """Boolean visual hull ``[R, R, R]`` over ``dataset.scene_aabb`` (see the module docstring).

    A voxel seen by fewer than ``min_views`` views stays occupied (nothing carved it).
    """
    if resolution < 1:
        raise ConfigError(f"carving resolution must be >= 1, got {resolution}")
    if not 0.0 <= tolerance < 1.0:
        raise ConfigError(f"carving tolerance must be in [0, 1), got {tolerance}")
    cameras = torch.from_numpy(dataset.cameras(split)).double()
    if len(cameras) == 0:
        raise InputError(f"{dataset.root}: no '{split}' frames to carve the visual hull from")
    intrinsics = torch.from_numpy(dataset.intrinsics(split)).double()
    masks = torch.from_numpy(dataset.masks(split))
    H, W = dataset.image_size
    box = torch.as_tensor(dataset.scene_aabb, dtype=torch.float64)
    centres = grid.cell_points(torch.arange(resolution ** 3), box, resolution)
    half_diagonal = float((box[3:] - box[:3]).norm()) / resolution / 2
    seen = torch.zeros(len(centres), dtype=torch.int32)
    inside = torch.zeros(len(centres), dtype=torch.int32)
    for c2h, K, mask in zip(cameras, intrinsics, masks):
        row, col, in_frame = project_cells(centres, c2h, K, H, W)
        z = (centres - c2h[:3, 3]) @ c2h[:3, 2]
        front = z > 1e-6
        if front.any():
            radius_px = math.ceil(float(K[0, 0]) * half_diagonal / float(z[front].min()))
        else:
            radius_px = 0
        grown = F.max_pool2d(mask[None, None], 2 * radius_px + 1, stride=1,
                             padding=radius_px)[0, 0] if radius_px else mask
        hit = grown[row, col] > 0.5
        seen += in_frame.int()
        inside += (in_frame & hit).int()
    keep = (seen < min_views) | (inside >= (1.0 - tolerance) * seen)
    return keep.reshape(resolution, resolution, resolution)
