"""Foreground masks (person vs background): a segmentation model, or the landmark-hull fallback.

The background is not modelled, so the mask decides which rays cost nothing. The MediaPipe
selfie segmentation model (``selfie_segmentation.tflite``: RGB in [0, 1] at 256x256 -> one
foreground probability) runs through ``ai-edge-litert``, like the landmarker. Without a model,
:func:`hull_mask` grows the convex hull of the face landmarks upwards (hair) and downwards (neck):
documented as the lower-quality fallback (no real hair outline, no shoulders).
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence, Tuple

import numpy as np

from framework.core.errors import ConfigError, InputError


class SelfieSegmenter:
    """``segmenter(image [H, W, 3] uint8 RGB) -> mask [H, W] uint8 (0 / 255)``."""

    def __init__(self, model_path: "str | Path | None" = None, threshold: float = 0.5,
                 num_threads: int = 1):
        """``model_path`` None: the packaged model (``framework/data/models``, verified)."""
        from framework.data.models import SELFIE_SEGMENTATION, model_content

        if not 0.0 < threshold < 1.0:
            raise ConfigError(f"mask threshold={threshold}: must be in (0, 1)")
        path, content = model_content(model_path, SELFIE_SEGMENTATION, "segmentation model",
                                      "set data.segmentation_model or ROUNDTABLE_SEGMENTATION")
        try:
            from ai_edge_litert.interpreter import Interpreter
        except ImportError:
            raise ConfigError("segmentation masks need LiteRT: pip install "
                              "'roundtable[mediapipe]' (ai-edge-litert)") from None
        try:
            self._it = Interpreter(model_content=content, num_threads=num_threads)
            self._it.allocate_tensors()
        except (ValueError, RuntimeError) as err:
            raise InputError(f"segmentation model {path} is not a loadable .tflite: {err}") \
                from None
        inp = self._it.get_input_details()[0]
        self._input, self._output = inp["index"], self._it.get_output_details()[0]["index"]
        self._size = (int(inp["shape"][2]), int(inp["shape"][1]))  # (w, h)
        self.threshold = threshold

    def probability(self, image: np.ndarray) -> np.ndarray:
        """Foreground probability ``[H, W]`` float32 in [0, 1]."""
        import cv2

        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise InputError(f"segmentation needs an RGB uint8 image [H, W, 3], got "
                             f"{image.dtype} {list(image.shape)}")
        small = cv2.resize(image, self._size, interpolation=cv2.INTER_AREA)
        self._it.set_tensor(self._input, (small[None].astype(np.float32) / 255.0))
        self._it.invoke()
        prob = self._it.get_tensor(self._output)[0, :, :, 0]
        h, w = image.shape[:2]
        return np.clip(cv2.resize(prob, (w, h), interpolation=cv2.INTER_LINEAR), 0.0, 1.0)

    def __call__(self, image: np.ndarray) -> np.ndarray:
        return np.where(self.probability(image) >= self.threshold, 255, 0).astype(np.uint8)


def hull_mask(landmarks_2d: np.ndarray, image_size: Tuple[int, int],
              up: Sequence[float] = (0.0, -1.0), hair: float = 0.45, neck: float = 0.5,
              grow: float = 0.08) -> np.ndarray:
    """Mask ``[H, W]`` uint8 from the face hull, extended for hair and neck.

    ``up`` is the head's up direction in the image (unit 2-vector; project the head frame's -y
    to follow a tilted head). ``hair`` / ``neck`` extend the hull by that share of the face
    height along ``up`` / down (the neck as a band 60% of the face width), ``grow`` dilates it.
    """
    import cv2

    pts = np.asarray(landmarks_2d, np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 3 or not np.isfinite(pts).all():
        raise InputError(f"hull mask: finite landmarks [L>=3, 2] expected, got {list(pts.shape)}")
    for name, v in (("hair", hair), ("neck", neck), ("grow", grow)):
        if v < 0:
            raise ConfigError(f"hull mask {name}={v}: must be >= 0")
    u = np.asarray(up, np.float64)
    if u.shape != (2,) or np.linalg.norm(u) < 1e-9:
        raise InputError(f"hull mask: 'up' must be a non-zero 2-vector, got {up}")
    u = u / np.linalg.norm(u)
    side = np.array([-u[1], u[0]])
    along, across = pts @ u, pts @ side
    height, width = np.ptp(along), np.ptp(across)
    hull = pts[cv2.convexHull(pts.astype(np.float32), returnPoints=False).ravel()]
    top = hull[hull @ u >= np.median(along)]  # upper half of the hull, lifted for the hair
    centre_across = (across.min() + across.max()) / 2
    chin = along.min()
    neck_band = np.array([centre_across - 0.3 * width, centre_across + 0.3 * width])
    neck_pts = np.array([s * side + a * u for a in (chin + 0.1 * height, chin - neck * height)
                         for s in neck_band])
    shapes = [hull, np.concatenate([hull, top + hair * height * u]),
              neck_pts[[0, 1, 3, 2]]]
    h, w = image_size
    mask = np.zeros((h, w), np.uint8)
    for poly in shapes:
        ring = poly[cv2.convexHull(poly.astype(np.float32), returnPoints=False).ravel()]
        cv2.fillConvexPoly(mask, np.round(ring - 0.5).astype(np.int32), 255)
    k = int(round(grow * max(height, width)))
    if k > 0:
        mask = cv2.dilate(mask, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * k + 1,) * 2))
    return mask


def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two binary masks (non-zero = foreground)."""
    a, b = np.asarray(a) > 0, np.asarray(b) > 0
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 1.0
