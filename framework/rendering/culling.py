"""Which pixels of a view need rays: the head's projected bounds, the previous frame's mask.

* **Projected bounds**: the 8 corners of the occupied box projected into the image; their
  bounding rectangle holds every pixel whose ray can meet the box (the box is convex), so the
  rest of the image is the background exactly as an uncropped render would give it.
* **Previous frame's mask** (live): the last opacity dilated by a few pixels -- where the next
  frame's head can be if it moves less than that. An approximation, measured in
  ``bench/realtime.py``.
"""

from __future__ import annotations

import math
from typing import Optional, Tuple

import torch
import torch.nn.functional as F

from framework.core.contracts import check_tensor
from framework.core.errors import InputError
from framework.geometry.rigid import invert_rigid


def projected_bounds(K: torch.Tensor, camera_to_head: torch.Tensor, box: torch.Tensor,
                     height: int, width: int) -> Optional[Tuple[int, int, int, int]]:
    """Pixel rectangle ``(x0, y0, x1, y1)`` (half-open) covering the projection of ``box [6]``;
    the whole image when a corner lies behind the camera; None when the box is off-screen."""
    check_tensor("K", K, (3, 3))
    check_tensor("camera_to_head", camera_to_head, (4, 4))
    check_tensor("box", box, (6,))
    lo, hi = box[:3], box[3:]
    corners = torch.stack([torch.where(torch.tensor(bits, device=box.device).bool(), hi, lo)
                           for bits in ((0, 0, 0), (0, 0, 1), (0, 1, 0), (0, 1, 1), (1, 0, 0),
                                        (1, 0, 1), (1, 1, 0), (1, 1, 1))]).to(K)
    head_to_camera = invert_rigid(camera_to_head.to(K))
    cam = corners @ head_to_camera[:3, :3].T + head_to_camera[:3, 3]
    if (cam[:, 2] <= 0).any():
        return 0, 0, width, height
    uv = (cam @ K.T)[:, :2] / cam[:, 2:3]
    x0, y0 = (math.floor(v) for v in uv.amin(0).tolist())
    x1, y1 = (math.floor(v) + 1 for v in uv.amax(0).tolist())
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, width), min(y1, height)
    if x0 >= x1 or y0 >= y1:
        return None
    return x0, y0, x1, y1


def dilated_mask(opacity: torch.Tensor, radius: int, threshold: float = 0.01) -> torch.Tensor:
    """Pixels ``[H, W]`` (bool) within ``radius`` pixels of one with opacity above
    ``threshold``: where the next live frame's head can be if it moves less than that."""
    check_tensor("opacity", opacity, (None, None))
    if radius < 0:
        raise InputError(f"mask radius must be >= 0, got {radius}")
    grown = F.max_pool2d((opacity > threshold).float()[None, None], 2 * radius + 1, stride=1,
                         padding=radius)
    return grown[0, 0] > 0
