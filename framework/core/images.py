"""RGB float images ``[H, W, 3]`` in [0, 1]: writing them as PNG, and their error in dB. Shared
by training (previews), evaluation and rendering, so none of them imports another for it."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch

from framework.core.errors import RoundtableError
from framework.core.io import atomic_path


def psnr(mse: float) -> float:
    """Peak signal-to-noise ratio (dB) of a mean squared error on [0, 1] images."""
    return -10.0 * math.log10(max(mse, 1e-12))


def write_png(path: Path, image: torch.Tensor) -> None:
    """Write an RGB float image in [0, 1] ``[H, W, 3]`` atomically."""
    import cv2

    array = (image.detach().clamp(0, 1).cpu().numpy() * 255 + 0.5).astype(np.uint8)
    with atomic_path(path) as tmp:  # the temp name keeps the .png suffix OpenCV goes by
        if not cv2.imwrite(str(tmp), array[..., ::-1]):
            raise RoundtableError(f"could not write {path}")
