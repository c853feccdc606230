"""Frames from a video file, an image folder or a camera index, through OpenCV.

One iterator for all three, so the preprocess task and the live stream read frames the same way.
Frames are RGB ``uint8 [H, W, 3]`` (OpenCV decodes BGR; the conversion happens here, once).
A source that cannot be opened, or yields no frame, raises :class:`InputError` naming it.

Anything else is refused before it is opened: a named pipe, a device or a socket would block
the reader forever (``open`` waits for a writer), so a path must be a regular file or a folder
of them. Opening and reading a file or a camera time out (``OPEN_TIMEOUT_S``) instead of
waiting forever for a first frame that never comes.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, List, Optional, Union

import numpy as np

from framework.data.schema import DataConfig, data_schema
from framework.core.errors import ConfigError, InputError
from framework.core.ranges import above, at_least, check_ranges, one_of

VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
#: how long opening a video (or camera) and reading one frame may take
OPEN_TIMEOUT_S = 10.0


@dataclass
class Frame:
    """One decoded frame: ``index`` is its position in the source (before stride/start)."""

    index: int
    image: np.ndarray  # [H, W, 3] uint8 RGB
    time_s: float


class VideoSource:
    """Iterate frames of ``source``: a video path, an image-folder path, or a camera index.

    ``start``/``end`` are source frame indices (``end`` exclusive, None = to the end), ``stride``
    keeps every n-th frame, ``max_frames`` caps the number yielded; ``progress`` shows a tqdm bar.
    """

    def __init__(self, source: Union[str, int, Path], stride: int = 1, start: int = 0,
                 end: Optional[int] = None, max_frames: Optional[int] = None,
                 progress: bool = False):
        if stride < 1:
            raise ConfigError(f"video stride must be >= 1, got {stride}")
        if start < 0:
            raise ConfigError(f"video start must be >= 0, got {start}")
        if end is not None and end <= start:
            raise ConfigError(f"video end ({end}) must be greater than start ({start})")
        if max_frames is not None and max_frames < 1:
            raise ConfigError(f"video max_frames must be >= 1 (or null), got {max_frames}")
        self.stride, self.start, self.end, self.max_frames = stride, start, end, max_frames
        self.progress = progress
        self.kind, self.source = _classify(source)
        self.fps = 30.0
        self._files: List[Path] = []
        if self.kind == "folder":
            self._files = sorted(p for p in self.source.iterdir()
                                 if p.suffix.lower() in IMAGE_SUFFIXES) \
                if self.source.is_dir() else [self.source]
            for path in self._files:
                _require_regular(path, "image")
            if not self._files:
                raise InputError(f"image folder {self.source} holds no images "
                                 f"({', '.join(IMAGE_SUFFIXES)})")
        else:
            cap = self._open_capture()
            fps = cap.get(5)  # cv2.CAP_PROP_FPS
            self.fps = float(fps) if fps and np.isfinite(fps) and fps > 0 else 30.0
            self._count = int(cap.get(7))  # cv2.CAP_PROP_FRAME_COUNT (0 for cameras)
            cap.release()

    def __repr__(self) -> str:
        return f"VideoSource({self.kind}: {self.source})"

    @property
    def expected_frames(self) -> Optional[int]:
        """Frames the iteration will yield, when the source knows its length (not cameras)."""
        total = len(self._files) if self.kind == "folder" else self._count
        if self.kind == "camera" or total <= 0:
            return self.max_frames
        stop = total if self.end is None else min(self.end, total)
        n = max(0, -(-(stop - self.start) // self.stride))
        return n if self.max_frames is None else min(n, self.max_frames)

    def _open_capture(self):
        import cv2

        ms = int(OPEN_TIMEOUT_S * 1000)
        cap = cv2.VideoCapture(self.source if self.kind == "camera" else str(self.source),
                               cv2.CAP_ANY, [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, ms,
                                             cv2.CAP_PROP_READ_TIMEOUT_MSEC, ms])
        if not cap.isOpened():
            what = "camera" if self.kind == "camera" else "video file"
            raise InputError(f"cannot open {what} {self.source!s}: OpenCV could not open it "
                             "(missing codec, damaged file or no such device)")
        return cap

    def _raw(self) -> Iterator[tuple]:
        """(index, rgb) for every source frame from ``start`` on (before stride)."""
        import cv2

        if self.kind == "folder":
            for i, path in enumerate(self._files[self.start:], start=self.start):
                bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
                if bgr is None:
                    raise InputError(f"cannot read image {path} (damaged or not an image)")
                yield i, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            return
        cap = self._open_capture()
        try:
            if self.start and self.kind == "file":
                cap.set(1, self.start)  # cv2.CAP_PROP_POS_FRAMES
            i = self.start if self.kind == "file" else 0
            if self.kind == "camera":  # cameras cannot seek: drop the first frames
                for _ in range(self.start):
                    cap.read()
            while True:
                ok, bgr = cap.read()
                if not ok or bgr is None:
                    return
                yield i, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
                i += 1
        finally:
            cap.release()

    def __iter__(self) -> Iterator[Frame]:
        bar = None
        if self.progress:
            from tqdm import tqdm

            bar = tqdm(total=self.expected_frames, desc=f"reading {self.source}", unit="frame")
        yielded = 0
        try:
            for i, rgb in self._raw():
                if self.end is not None and i >= self.end:
                    break
                if (i - self.start) % self.stride:
                    continue
                yield Frame(i, rgb, i / self.fps)
                yielded += 1
                if bar is not None:
                    bar.update(1)
                if self.max_frames is not None and yielded >= self.max_frames:
                    break
            else:  # the source ran out: before the frame count its header announces?
                # (the count is often estimated from duration x fps and one frame high, e.g.
                # ../shared/data/no_face.mp4 announces 13 and holds 12: one frame short is
                # not a damaged file)
                expected = self.expected_frames
                if self.kind == "file" and expected is not None and yielded < expected - 1:
                    warnings.warn(f"video {self.source} ended early: read {yielded} of the "
                                  f"{expected} frames its header announces (truncated or "
                                  "damaged file?)", stacklevel=2)
        finally:
            if bar is not None:
                bar.close()
        if yielded == 0:
            raise InputError(f"{self.kind} {self.source} yielded no frames "
                             f"(start={self.start}, end={self.end}, stride={self.stride})")


def _classify(source: Union[str, int, Path]) -> tuple:
    """('camera', int) | ('folder', Path: a directory or one image) | ('file', Path)."""
    if isinstance(source, bool):
        raise ConfigError(f"video source must be a path or a camera index, got {source!r}")
    if isinstance(source, int) or (isinstance(source, str) and source.strip().isdigit()):
        return "camera", int(source)
    if source is None or str(source).strip() == "":
        raise ConfigError("video source is empty: give a video file, an image folder or a "
                          "camera index (data.source=...)")
    path = Path(str(source)).expanduser()
    if not path.exists():
        raise InputError(f"video source {path} does not exist")
    if not path.is_dir():
        _require_regular(path, "video source")
    if path.is_dir() or path.suffix.lower() in IMAGE_SUFFIXES:
        return "folder", path  # a single image is a folder of one
    if path.suffix.lower() not in VIDEO_SUFFIXES:
        raise InputError(f"video source {path}: unknown file type '{path.suffix}' "
                         f"(expected one of {', '.join(VIDEO_SUFFIXES)})")
    return "file", path


def _require_regular(path: Path, what: str) -> None:
    if not path.is_file():  # a FIFO, a device, a socket (links are followed)
        raise InputError(f"{what} {path} is not a regular file (a named pipe, a device or a "
                         "socket?); give a video file, an image folder or a camera index")


def read_frames(source: Union[str, int, Path], **options) -> List[Frame]:
    """All frames of ``source`` as a list (see :class:`VideoSource` for the options)."""
    return list(VideoSource(source, **options))


@data_schema("video")
@dataclass
class VideoDataConfig(DataConfig):
    """``data=video``: a real clip -> MediaPipe landmarks -> pose -> masks -> crops."""

    #: a video file, an image folder, or a camera index (``0``).
    source: str = ""
    #: read every ``stride``-th frame of the source.
    stride: int = 1
    #: first frame read (source frame index).
    start: int = 0
    #: frame index to stop before; null: the end of the source.
    end: Optional[int] = None
    #: frames kept at most (after ``stride``); null: all.
    max_frames: Optional[int] = None
    #: the FaceLandmarker bundle (``face_landmarker.task``); null: the packaged one.
    landmark_model: Optional[str] = "${oc.env:ROUNDTABLE_FACE_LANDMARKER,null}"
    #: the landmarker's face-detection confidence threshold.
    min_detection_confidence: float = 0.5
    #: the landmarker's face-presence confidence threshold.
    min_presence_confidence: float = 0.5
    #: temporal smoothing of the landmarks (Gaussian sigma in frames; 0: off).
    smoothing: float = 1.0
    #: ``segmentation`` (the model below) or ``hull`` (landmark hull + hair + neck: fallback).
    mask: str = "segmentation"
    #: the selfie segmentation ``.tflite``; null: the packaged one.
    segmentation_model: Optional[str] = "${oc.env:ROUNDTABLE_SEGMENTATION,null}"
    #: segmentation score above which a pixel is the person.
    mask_threshold: float = 0.5
    #: hull fallback: the hair's extension above the brow (face sizes).
    hull_hair: float = 0.45
    #: the hull's neck extension below the chin (face sizes).
    hull_neck: float = 0.5
    #: the hull's dilation (face sizes).
    hull_grow: float = 0.08
    #: crop side as a multiple of the landmark extent.
    crop_scale: float = 1.9
    #: upward shift of the crop's centre (face sizes).
    crop_shift_up: float = 0.12
    #: temporal smoothing of the crop box (sigma in frames).
    crop_smoothing: float = 2.0
    #: show a progress bar while preprocessing.
    progress: bool = True

    def __post_init__(self) -> None:
        super().__post_init__()
        if str(self.source).strip() == "":
            raise ConfigError("data.source is empty: give a video file, an image folder or a "
                              "camera index (data.source=clip.mp4)")
        check_ranges("data", self, mask=one_of(("segmentation", "hull")),
                     smoothing=at_least(0), crop_smoothing=at_least(0), crop_scale=above(0))

