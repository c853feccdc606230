"""Frames the field should not learn: something covers the face, or the pose fit is poor.

Three signals per frame, each a share or a ratio, so no threshold depends on the resolution:

- ``appearance_change``: the share of the face that looks unlike the rest of the clip.
  :class:`FaceUnwrap` maps the face, by its landmarks, into a fixed texture (barycentric
  coordinates on a Delaunay triangulation of the clip's median landmark layout, so a texel is
  the same spot of the face in every frame, whatever the pose and expression). Each frame's gain
  is matched to the clip's median texture; a texel has changed when a channel differs from the
  median by more than ``TEXEL_TOLERANCE``, or when it falls outside the image. Texels of
  triangles foreshortened below ``FORESHORTENED`` of their usual area (the far side of a turned
  face) do not count in that frame.
- ``region_change``: the same, within the face's regions where a hand goes (the texture's
  4x4 grid without its top row: the eyes, nose, mouth and chin, left to right); the largest
  share. A hand over the mouth, one eye or the chin changes a third to two thirds of its
  region but only 5-15% of the face, which ``appearance_change`` cannot tell from a talking
  face. The top row is left out: on a turning clip (``carphone.mp4``) hair and background at
  the top edge change up to a quarter of a clean frame's region there. Measured with pasted
  skin-coloured blobs on the shared clips (``tests/test_frame_quality.py``): clean frames at
  most 0.15, occluded ones at least 0.33; the limit is 0.25, and also
  ``REGION_MEDIAN_FACTOR`` times the clip's median (``region_ratio`` > 1), so a clip whose
  texture never registers well (landmarks sliding as the head turns) is not all flagged.
- ``outside_mask``: the share of the landmark hull that the person mask leaves out (a
  segmentation that cut into the face, or an object in front of it that the segmenter calls
  background).
- ``fit_ratio``: the pose fit's reprojection RMS over ``max(clip median, FIT_FLOOR_PX)``: a fit
  much worse than the clip's usual one (the floor keeps a sub-pixel fit from ever counting as
  poor).

Why appearance carries the detection: with an opaque block pasted over half the face of the
shared webcam clip, MediaPipe's presence score stays at 1.0, the selfie segmenter counts the
block as person (at most 2.3% of the hull outside its mask) and the fit's RMS moves by at most
20%: the landmark model draws a plausible face under the block. The measured shares and the
chosen thresholds are in ``docs/capture.md`` (frame quality).

Limits: an occluder present in most of the clip is its median appearance and goes unseen; one
covering less than about a quarter of the face is not flagged.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Dict, List, Optional, Tuple

import numpy as np

from framework.core.errors import InputError

#: a texel has changed when a channel differs from the clip's median by more (of 255).
TEXEL_TOLERANCE = 30.0
#: texels of triangles shrunk below this share of their usual area do not count.
FORESHORTENED = 0.5
#: the clip's median RMS is floored at this many pixels, so a sub-pixel fit never counts as poor.
FIT_FLOOR_PX = 0.5
#: the face texture's grid of regions per side (``region_change``), the rows that count (the
#: forehead row does not), and the least share of the face's texels a region must hold.
REGIONS = 4
REGION_ROWS = (1, 2, 3)
REGION_MIN_SHARE = 0.03
#: ... and the least share of a region's texels that must count in a frame for it to be judged
REGION_MIN_COUNTED = 0.5
#: a region counts as occluded only beyond this many times the clip's median region share: a
#: clip whose landmarks slide on the face as it turns (MediaPipe on the procedural head at 40
#: degrees: median 0.34, 78 of 110 frames above 0.25) changes every region in every frame.
REGION_MEDIAN_FACTOR = 4.0
#: frames the clip's median texture is taken from (spread over the clip): enough for a robust
#: median, and the memory stays bounded on long clips.
REFERENCE_FRAMES = 256


@dataclass(frozen=True)
class Limits:
    """Above these a frame is excluded from training and from the held-out scores."""

    appearance_change: float = 0.25
    region_change: float = 0.25
    outside_mask: float = 0.2
    fit_ratio: float = 2.0


class FaceUnwrap:
    """``unwrap(image, landmarks) -> (texels [N, 3] uint8, visible [N], counted [N])``.

    ``layout [L, 2]``: the clip's typical landmark positions (the median), which fix the
    triangulation and the texture's ``size x size`` grid (``N`` texels inside the face).
    ``visible``: the texel's source lies inside the image; ``counted``: its triangle is not
    foreshortened in this frame.
    """

    def __init__(self, layout: np.ndarray, size: int = 48):
        from scipy.spatial import Delaunay, QhullError

        layout = np.asarray(layout, np.float64)
        if layout.ndim != 2 or layout.shape[1] != 2 or len(layout) < 3 \
                or not np.isfinite(layout).all():
            raise InputError(f"face unwrap: finite landmarks [L>=3, 2] expected, got "
                             f"{list(layout.shape)}")
        span = float(np.ptp(layout, axis=0).max())
        points = (layout - layout.min(0)) / max(span, 1e-9) * size
        try:
            tri = Delaunay(points)
        except QhullError:
            raise InputError("face unwrap: the landmarks are degenerate (all on a line)") \
                from None
        ys, xs = np.mgrid[0:size, 0:size]
        grid = np.stack([xs + 0.5, ys + 0.5], -1).reshape(-1, 2)
        simplex = tri.find_simplex(grid)
        inside = simplex >= 0
        affine = tri.transform[simplex[inside]]
        b = np.einsum("nij,nj->ni", affine[:, :2], grid[inside] - affine[:, 2])
        self.triangles = tri.simplices
        #: each texel's cell of the texture's REGIONS x REGIONS grid (row-major, top row 0)
        cell = np.minimum((grid[inside] / size * REGIONS).astype(int), REGIONS - 1)
        self.texel_cell = cell[:, 1] * REGIONS + cell[:, 0]
        self.texel_triangle = simplex[inside]
        self.barycentric = np.concatenate([b, 1.0 - b.sum(1, keepdims=True)], 1)
        self.reference_area = _signed_areas(points, self.triangles)
        # slivers on the hull have no stable area ratio: never count them
        self.solid = np.abs(self.reference_area) > 1e-3 * np.abs(self.reference_area).sum() \
            / len(self.triangles)

    def __call__(self, image: np.ndarray, landmarks: np.ndarray
                 ) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        import cv2

        p = np.asarray(landmarks, np.float64)
        corners = p[self.triangles[self.texel_triangle]]  # [N, 3, 2]
        source = np.einsum("nk,nkd->nd", self.barycentric, corners)
        h, w = image.shape[:2]
        visible = (source[:, 0] >= 0) & (source[:, 0] <= w) & (source[:, 1] >= 0) \
            & (source[:, 1] <= h)
        maps = (source - 0.5).astype(np.float32)[None]  # OpenCV samples at integer centres
        texels = cv2.remap(image, maps[..., 0], maps[..., 1], cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_CONSTANT, borderValue=0)[0]
        ratio = _signed_areas(p, self.triangles) / np.where(self.solid, self.reference_area, 1.0)
        scale = np.median(ratio[self.solid]) if self.solid.any() else 1.0
        kept = self.solid & (ratio >= FORESHORTENED * scale)
        return texels, visible, kept[self.texel_triangle]


def _signed_areas(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    a, b, c = (points[triangles[:, i]] for i in range(3))
    return 0.5 * ((b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0])


def _changed_texels(texels: np.ndarray, visible: np.ndarray, counted: np.ndarray
                    ) -> Tuple[np.ndarray, np.ndarray]:
    """``(changed, counts)`` ``[F, N]``: texels unlike the clip's median texture, and the
    texels that count. The median is taken twice: once raw, to match each frame's gain
    (exposure drift is not an occluder), then over the gain-matched frames."""
    values = np.asarray(texels, np.float32)
    seen = np.asarray(visible, bool) & np.asarray(counted, bool)
    pick = np.unique(np.linspace(0, len(values) - 1, min(len(values), REFERENCE_FRAMES))
                     .round().astype(int))

    def median(x):
        with warnings.catch_warnings():  # a texel no frame counts has no median: NaN
            warnings.simplefilter("ignore", RuntimeWarning)
            return np.nanmedian(np.where(seen[pick, :, None], x[pick], np.nan), axis=0)

    def brightness(x, where):
        return float(np.median(x[where].sum(-1))) if where.any() else 0.0

    reference = median(values)
    known = np.isfinite(reference).all(-1)
    gains = np.array([brightness(reference, s & known) / max(brightness(v, s & known), 1.0)
                      for v, s in zip(values, seen)], np.float32)
    matched = values * gains[:, None, None]
    reference = median(matched)
    known = np.isfinite(reference).all(-1)
    differs = np.abs(matched - np.nan_to_num(reference)).max(-1) > TEXEL_TOLERANCE
    counts = np.asarray(counted, bool) & known
    return (differs | ~np.asarray(visible, bool)) & counts, counts


def appearance_change(texels: np.ndarray, visible: np.ndarray, counted: np.ndarray
                      ) -> np.ndarray:
    """Per frame, the share of its counted texels unlike the clip's median texture ``[F]``.
    ``texels [F, N, 3]``, ``visible`` / ``counted`` ``[F, N]`` from :class:`FaceUnwrap`."""
    changed, counts = _changed_texels(texels, visible, counted)
    return changed.sum(1) / np.maximum(counts.sum(1), 1)


def face_changes(texels: np.ndarray, visible: np.ndarray, counted: np.ndarray,
                 texel_cell: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Per frame ``[F]`` each: :func:`appearance_change`, and the largest share of a region's
    counted texels unlike the clip over the regions of ``REGION_ROWS`` (``texel_cell`` from
    :class:`FaceUnwrap`); the clip's median texture is computed once for both."""
    changed, counts = _changed_texels(texels, visible, counted)
    whole = changed.sum(1) / np.maximum(counts.sum(1), 1)
    cell = np.asarray(texel_cell)
    shares = [np.zeros(len(changed))]
    for row in REGION_ROWS:
        for col in range(REGIONS):
            sel = cell == row * REGIONS + col
            if sel.sum() < REGION_MIN_SHARE * len(cell):
                continue
            counted_here = counts[:, sel].sum(1)
            share = changed[:, sel].sum(1) / np.maximum(counted_here, 1)
            # a region mostly turned away or foreshortened in a frame is not judged there
            shares.append(np.where(counted_here >= REGION_MIN_COUNTED * sel.sum(), share, 0.0))
    return whole, np.max(np.stack(shares), axis=0)


def outside_mask(landmarks: np.ndarray, mask: np.ndarray) -> float:
    """Share of the landmarks' convex hull (rasterised on ``mask``'s grid) where ``mask`` is
    background (< 128); 0 when the hull covers no pixel."""
    import cv2

    pts = np.asarray(landmarks, np.float64)
    hull = np.zeros(mask.shape[:2], np.uint8)
    ring = cv2.convexHull(pts.astype(np.float32)).reshape(-1, 2)
    cv2.fillConvexPoly(hull, np.round(ring - 0.5).astype(np.int32), 1)
    inside = hull > 0
    return float((np.asarray(mask)[inside] < 128).mean()) if inside.any() else 0.0


def frame_quality(appearance: np.ndarray, region: np.ndarray, outside: np.ndarray,
                  rms_px: np.ndarray) -> List[Dict[str, float]]:
    """The per-frame ``quality`` records of the dataset (keys in ``docs/capture.md``)."""
    rms = np.asarray(rms_px, np.float64)
    ratio = rms / max(float(np.median(rms)), FIT_FLOOR_PX)
    region = np.asarray(region, np.float64)
    region_ratio = region / max(REGION_MEDIAN_FACTOR * float(np.median(region)), 1e-6)
    return [{"appearance_change": float(a), "region_change": float(g),
             "region_ratio": float(gr), "outside_mask": float(o), "fit_rms_px": float(r),
             "fit_ratio": float(q)}
            for a, g, gr, o, r, q in zip(appearance, region, region_ratio, outside, rms, ratio)]


def exclusion(quality: Dict[str, float], limits: Limits) -> Optional[str]:
    """Why a frame is not to be learnt (every limit it exceeds), or None."""
    reasons = []
    if quality["appearance_change"] > limits.appearance_change:
        reasons.append(f"occluded: {quality['appearance_change']:.0%} of the face unlike "
                       "the clip")
    elif quality["region_change"] > limits.region_change and quality["region_ratio"] > 1.0:
        reasons.append(f"occluded: {quality['region_change']:.0%} of an eye, nose, mouth or "
                       "chin region unlike the clip")
    if quality["outside_mask"] > limits.outside_mask:
        reasons.append(f"face outside the mask: {quality['outside_mask']:.0%}")
    if quality["fit_ratio"] > limits.fit_ratio:
        reasons.append(f"poor pose fit: {quality['fit_ratio']:.1f}x the clip's error")
    return "; ".join(reasons) or None
