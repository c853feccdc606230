"""Writing MP4 video atomically with OpenCV (a crash never leaves a truncated file behind)."""

from __future__ import annotations

from pathlib import Path
from typing import Iterable

import numpy as np

from framework.core.errors import RoundtableError
from framework.core.io import atomic_path


def write_mp4(path: "str | Path", frames: Iterable[np.ndarray], fps: float) -> int:
    """Write RGB uint8 frames ``[H, W, 3]`` (all the same size) as MP4; returns the count."""
    import cv2

    path = Path(path)
    count = 0
    with atomic_path(path) as tmp:
        writer = None
        try:
            for frame in frames:
                frame = np.ascontiguousarray(frame[..., ::-1])
                if writer is None:
                    height, width = frame.shape[:2]
                    writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), fps,
                                             (width, height))
                    if not writer.isOpened():
                        raise RoundtableError(f"OpenCV cannot write MP4 video to {path}")
                writer.write(frame)
                count += 1
        finally:
            if writer is not None:
                writer.release()
        if count == 0:
            raise RoundtableError(f"no frames to write to {path}")
    return count
