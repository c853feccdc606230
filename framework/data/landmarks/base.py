"""What a landmark source returns, and offline temporal smoothing of a clip's landmarks."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field, replace
from typing import List, Optional, Tuple

import numpy as np

from framework.core.errors import ConfigError, InputError


@dataclass
class LandmarkResult:
    """Landmarks of one face in one frame, in continuous image pixels (centres at +0.5).

    ``points_3d`` adds the source's depth (MediaPipe: relative depth in pixel units, larger is
    farther) when it has one; ``blendshapes`` holds MediaPipe's 52 ARKit scores when computed.
    """

    points_2d: np.ndarray  # [L, 2]
    confidence: float
    points_3d: Optional[np.ndarray] = None  # [L, 3]
    blendshapes: Optional[np.ndarray] = None  # [52]


@dataclass
class LandmarkLayout:
    """What a landmark index means: which points are stable, and where they sit on a head.

    ``reference [L, 3]``: a typical (or, for the synthetic head, the true) neutral face in the
    head frame, metres, NaN where unknown; it fixes the scale, axes and origin of a face model
    built from a clip. ``stable``: indices that do not move with expression (forehead, nose
    bridge, temples, ears), with optional positive ``stable_weights``.
    """

    name: str
    reference: np.ndarray
    stable: np.ndarray
    stable_weights: Optional[np.ndarray] = None

    @property
    def num_landmarks(self) -> int:
        return self.reference.shape[0]


@dataclass
class LandmarkTrack:
    """A clip's landmarks: the frames with a face, in order, and the ids of those without."""

    frame_ids: np.ndarray  # [F] source frame index
    points_2d: np.ndarray  # [F, L, 2] pixels
    confidence: np.ndarray  # [F]
    image_size: Tuple[int, int]  # (H, W) of the source frames
    layout: LandmarkLayout
    points_3d: Optional[np.ndarray] = None  # [F, L, 3] source depth (see LandmarkResult)
    blendshapes: Optional[np.ndarray] = None  # [F, 52]
    skipped: List[int] = field(default_factory=list)

    def __post_init__(self) -> None:
        F = len(self.frame_ids)
        L = self.layout.num_landmarks
        if F == 0:
            raise InputError("no frame of the clip has a face (every frame was skipped)")
        if self.points_2d.shape != (F, L, 2) or self.confidence.shape != (F,):
            raise InputError(f"landmark track: points [F={F}, L={L}, 2] and confidence [F] "
                             f"expected, got {list(self.points_2d.shape)} and "
                             f"{list(self.confidence.shape)}")
        if not np.isfinite(self.points_2d).all():
            raise InputError("landmark track contains NaN or inf landmarks")

    @classmethod
    def collect(cls, results: List[Tuple[int, Optional[LandmarkResult]]], image_size, layout,
                source: str = "the clip") -> "LandmarkTrack":
        """Stack ``(frame id, result | None)`` pairs; frames without a face are recorded."""
        found = [(i, r) for i, r in results if r is not None]
        skipped = [int(i) for i, r in results if r is None]
        if not found:
            raise InputError(f"no face found in any of the {len(results)} frames of {source}")
        stack = lambda get: None if get(found[0][1]) is None else \
            np.stack([np.asarray(get(r), np.float64) for _, r in found])
        return cls(np.array([i for i, _ in found], np.int64), stack(lambda r: r.points_2d),
                   np.array([r.confidence for _, r in found], np.float64),
                   tuple(image_size), layout, stack(lambda r: r.points_3d),
                   stack(lambda r: r.blendshapes), skipped)


    def smoothed(self, sigma: float) -> "LandmarkTrack":
        """A copy with 2-D (and 3-D) landmarks smoothed over time; gaps (skipped frames, and
        jumps in frame id) are never bridged."""
        ids = np.asarray(self.frame_ids)
        step = np.diff(ids).min() if len(ids) > 1 else 1
        slot = (ids - ids[0]) // max(step, 1)
        present = np.zeros(slot[-1] + 1, bool)
        present[slot] = True

        def smooth(x):
            if x is None:
                return None
            full = np.zeros((len(present),) + x.shape[1:])
            full[slot] = x
            return smooth_tracks(full, present, sigma)[slot]

        return replace(self, points_2d=smooth(self.points_2d), points_3d=smooth(self.points_3d))

    def unprojected(self, K: np.ndarray, rounds: int = 3) -> "LandmarkTrack":
        """A copy whose ``points_3d`` are metric camera-frame points, from a source whose 3-D
        landmarks are image pixels plus a relative depth in pixel units (MediaPipe).

        Why: a face model built from pixel coordinates bakes each frame's perspective into
        its shape (at 0.5 m the nose is ~20% more magnified than the ears), so the model is
        wrong in a way that changes with the head's turn and the poses fitted with it
        disagree between frames. Like MediaPipe's own geometry pipeline, each frame is lifted
        through the camera: depth ``Z = Z0 + a z`` with ``a`` metres per pixel at the face
        (``Z0 = a f``), ``X, Y = (u - c) Z / f``, and ``a`` refined by a similarity fit of the
        lifted points onto the layout's metric reference (its stable points).
        """
        from framework.geometry.rigid import kabsch

        if self.points_3d is None:
            raise InputError("unprojected: the landmark source gives no depth")
        K = np.asarray(K, np.float64)
        f, c = 0.5 * (K[0, 0] + K[1, 1]), K[:2, 2]
        stable = np.asarray(self.layout.stable)
        ref = np.asarray(self.layout.reference, np.float64)[stable]
        P = np.asarray(self.points_3d, np.float64)
        target = np.broadcast_to(ref, P[:, stable].shape).copy()

        def scale_onto_reference(points):  # per frame: the similarity's scale
            T, _ = kabsch(points[:, stable], target, scale=True)
            return np.cbrt(np.linalg.det(np.asarray(T)[:, :3, :3]))[:, None]

        a = scale_onto_reference(P)  # metres per pixel at the face, per frame
        for _ in range(rounds):
            Z = a * f + a * (P[..., 2] - P[..., 2].mean(1, keepdims=True))
            lifted = np.concatenate([(P[..., :2] - c) * Z[..., None] / f, Z[..., None]], -1)
            a = a * scale_onto_reference(lifted)
        return replace(self, points_3d=lifted)


class LandmarkSource(ABC):
    """``detect(image [H, W, 3] uint8 RGB) -> LandmarkResult | None`` (None: no face).

    Sources may track between calls (video order); ``reset()`` forgets the track.
    """

    layout: LandmarkLayout

    @abstractmethod
    def detect(self, image: np.ndarray) -> Optional[LandmarkResult]:
        ...

    def reset(self) -> None:
        """Forget any track kept between frames; default: nothing kept."""

    @staticmethod
    def check_image(image: np.ndarray) -> np.ndarray:
        image = np.asarray(image)
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise InputError(f"landmark detection needs an RGB uint8 image [H, W, 3], got "
                             f"{image.dtype} {list(image.shape)}")
        return image


def smooth_tracks(points: np.ndarray, present: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian-smooth landmark tracks ``[F, L, D]`` over time, within runs of present frames.

    Offline (the whole clip is known), so the filter is centred and adds no lag. Frames without
    a face (``present[f]`` False) split the clip: smoothing never bridges a gap. ``sigma`` is in
    frames; 0 returns the input unchanged.
    """
    if sigma < 0 or not np.isfinite(sigma):
        raise ConfigError(f"landmark smoothing sigma={sigma}: must be >= 0 frames")
    points = np.asarray(points, np.float64)
    present = np.asarray(present, bool)
    if points.ndim != 3 or present.shape != points.shape[:1]:
        raise InputError(f"smooth_tracks: points [F, L, D] and present [F] expected, got "
                         f"{list(points.shape)} and {list(present.shape)}")
    out = points.copy()
    if sigma == 0:
        return out
    radius = int(np.ceil(3 * sigma))
    taps = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma) ** 2)
    for start, stop in _runs(present):
        n = stop - start
        idx = np.arange(n)[:, None] + np.arange(-radius, radius + 1)[None]
        weights = np.where((idx >= 0) & (idx < n), taps[None], 0.0)  # truncate at run ends
        weights /= weights.sum(1, keepdims=True)
        run = points[start:stop]
        out[start:stop] = np.einsum("fk,fkld->fld", weights, run[np.clip(idx, 0, n - 1)])
    return out


def _runs(present: np.ndarray) -> List[tuple]:
    """[(start, stop)] of consecutive True values."""
    edges = np.diff(np.concatenate([[0], present.astype(int), [0]]))
    return list(zip(np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0]))
