"""Head crops: a stable square box per frame, the resampled crop, and its exact intrinsics.

The box follows the face landmarks, is smoothed over time (a jittering crop would be jitter the
NeRF has to explain) and keeps one side length for the whole clip by default, so the head's
scale in the crops follows its true distance. Cropping and resizing are one affine resampling;
the intrinsics go through ``crop_intrinsics`` / ``resize_intrinsics`` (framework.geometry.cameras),
so a point projects to the same place on the crop as on the frame, mapped by the same box.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from framework.data.landmarks.base import smooth_tracks
from framework.core.errors import ConfigError, InputError


@dataclass
class CropBox:
    """Square box in source pixels: top-left ``(x0, y0)`` and ``side`` (continuous coords)."""

    x0: float
    y0: float
    side: float

    def to_crop(self, points: np.ndarray, size: int) -> np.ndarray:
        """Source pixel coordinates ``[..., 2]`` -> crop pixel coordinates."""
        return (np.asarray(points, np.float64) - [self.x0, self.y0]) * (size / self.side)


def crop_boxes(landmarks_2d: np.ndarray, scale: float = 1.9, shift_up: float = 0.12,
               smooth_sigma: float = 2.0, fixed_side: bool = True) -> list:
    """One :class:`CropBox` per frame of ``landmarks_2d [F, L, 2]``.

    Centre: the landmarks' box centre, moved up by ``shift_up`` of the face size (room for the
    hair); side: ``scale`` times the larger landmark extent (the clip's median when
    ``fixed_side``); centres (and sides) Gaussian-smoothed over ``smooth_sigma`` frames.
    """
    pts = np.asarray(landmarks_2d, np.float64)
    if pts.ndim != 3 or pts.shape[-1] != 2 or not np.isfinite(pts).all():
        raise InputError(f"crop boxes: finite landmarks [F, L, 2] expected, got {list(pts.shape)}")
    if scale <= 0:
        raise ConfigError(f"crop scale={scale}: must be > 0")
    lo, hi = pts.min(1), pts.max(1)
    extent = (hi - lo).max(1)
    centre = (lo + hi) / 2 - np.array([0.0, shift_up]) * extent[:, None]
    side = scale * (np.full_like(extent, np.median(extent)) if fixed_side else extent)
    track = np.concatenate([centre, side[:, None]], 1)[:, None]  # [F, 1, 3]
    track = smooth_tracks(track, np.ones(len(pts), bool), smooth_sigma)[:, 0]
    return [CropBox(c[0] - c[2] / 2, c[1] - c[2] / 2, c[2]) for c in track]


def crop_image(image: np.ndarray, box: CropBox, size: int, nearest: bool = False) -> np.ndarray:
    """Resample ``box`` of ``image`` to ``[size, size]`` (outside the frame: black / 0).

    Crop pixel centre ``i + 0.5`` samples source coordinate ``x0 + (i + 0.5) * side / size``
    (OpenCV indexes pixel centres at integers, hence the half-pixel terms). ``nearest`` for masks.
    """
    import cv2

    if size < 1 or box.side <= 0:
        raise InputError(f"crop: size {size} and box side {box.side} must be positive")
    s = box.side / size
    matrix = np.array([[s, 0.0, box.x0 + 0.5 * s - 0.5], [0.0, s, box.y0 + 0.5 * s - 0.5]])
    interp = cv2.INTER_NEAREST if nearest else (cv2.INTER_AREA if s > 1 else cv2.INTER_LINEAR)
    if interp == cv2.INTER_AREA:  # warpAffine has no area filter: pre-blur instead
        sigma = 0.5 * (s - 1)
        image = cv2.GaussianBlur(image, (0, 0), sigma) if sigma > 0.05 else image
        interp = cv2.INTER_LINEAR
    return cv2.warpAffine(image, matrix, (size, size), flags=interp | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def crop_intrinsics_for(K: np.ndarray, box: CropBox, size: int) -> np.ndarray:
    """Intrinsics of the ``size`` x ``size`` crop of ``box``: crop, then resize (exact)."""
    from framework.geometry.cameras import crop_intrinsics, resize_intrinsics

    s = size / box.side
    return resize_intrinsics(crop_intrinsics(np.asarray(K, np.float64), box.x0, box.y0), s, s)
