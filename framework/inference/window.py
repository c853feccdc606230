"""The live stream's optional window (``stream.window``): OpenCV's highgui where a display is
there, else a one-line note and the video file alone -- a headless machine must not fail."""

from __future__ import annotations

import os
import sys
from typing import Iterable, Iterator

import cv2
import numpy as np


def shown(images: Iterable[np.ndarray], window: bool) -> Iterator[np.ndarray]:
    """Pass ``images`` (RGB uint8) through, showing each in a window when asked and possible."""
    if not window:
        yield from images
        return
    name = "roundtable stream"
    try:
        if sys.platform.startswith("linux") and not os.environ.get("DISPLAY"):
            raise cv2.error("no DISPLAY")
        cv2.namedWindow(name)
    except cv2.error as err:
        print(f"stream: no window ({str(err).splitlines()[0]}); writing the video only")
        yield from images
        return
    try:
        for image in images:
            cv2.imshow(name, image[..., ::-1])
            cv2.waitKey(1)
            yield image
    finally:
        cv2.destroyWindow(name)
