"""Landmark sources: BlazeFace decoding, ROI warps, smoothing, the LiteRT FaceLandmarker on a
real clip (skipped without ../shared/data), and clip tracks."""

from pathlib import Path

import numpy as np
import pytest

from framework.data.landmarks import LandmarkLayout, LandmarkResult, LandmarkTrack, smooth_tracks
from framework.data.landmarks.mediapipe import (Roi, blazeface_anchors, decode_detections, warp_crop)
from framework.core.errors import ConfigError, InputError

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
BUNDLE = DATA / "face_landmarker.task"
needs_data = pytest.mark.skipif(not BUNDLE.exists(), reason=f"real test data not found in {DATA}")


def test_blazeface_anchors():
    a = blazeface_anchors()
    assert a.shape == (896, 2)
    np.testing.assert_allclose(a[0], a[1])  # 2 anchors per 16x16 cell
    np.testing.assert_allclose(a[0], [1 / 32, 1 / 32])
    np.testing.assert_allclose(a[512], [1 / 16, 1 / 16])  # first 8x8 cell (6 per cell)
    np.testing.assert_allclose(a[512:518], np.repeat(a[512:513], 6, 0))
    assert (a > 0).all() and (a < 1).all()


def test_decode_and_weighted_nms():
    """Two overlapping boxes merge into their score-weighted mean; a far one stays apart."""
    reg = np.zeros((896, 16), np.float32)
    logits = np.full(896, -10.0, np.float32)
    anchors = blazeface_anchors()
    i, j, k = 100, 101, 700
    reg[i, :4] = [0.0, 0.0, 40.0, 40.0]  # 128-pixel units: box side 40 / 128
    reg[j, :4] = [2.56, 0.0, 40.0, 40.0]  # same cell, shifted by 0.02
    reg[k, :4] = [0.0, 0.0, 20.0, 20.0]
    reg[i, 4:6] = [-5.12, -2.56]  # keypoint 0 offset (-0.04, -0.02)
    reg[j, 4:6] = [-5.12, -2.56]
    logits[[i, j, k]] = [3.0, 1.0, 2.0]
    found = decode_detections(reg, logits, min_score=0.5)
    assert len(found) == 2
    sig = lambda x: 1 / (1 + np.exp(-x))
    merged = max(found, key=lambda d: d.score)
    wi, wj = sig(3.0), sig(1.0)
    expect_x = (wi * anchors[i, 0] + wj * (anchors[j, 0] + 0.02)) / (wi + wj)
    assert merged.score == pytest.approx(wi)
    assert merged.centre[0] == pytest.approx(expect_x, abs=1e-6)
    np.testing.assert_allclose(merged.size, [40 / 128, 40 / 128], atol=1e-6)
    np.testing.assert_allclose(merged.keypoints[0], anchors[i] + [-0.04, -0.02], atol=1e-6)
    assert decode_detections(reg, logits, min_score=0.99) == []


def test_roi_warp_matches_its_affine_map():
    """Bilinear sampling of a linear ramp is exact: crop pixel i holds the ramp at L (i+.5) + b."""
    ys, xs = np.mgrid[0:200, 0:300] + 0.5
    image = np.stack([xs, ys, xs + ys], -1).astype(np.float32)
    roi = Roi(np.array([150.0, 95.0]), 80.0, np.deg2rad(25.0))
    L, b = roi.linear(32), roi.offset(32)
    crop = warp_crop(image, L, b, 32)
    jj, ii = np.mgrid[0:32, 0:32] + 0.5
    src = np.stack([ii, jj], -1) @ L.T + b
    np.testing.assert_allclose(crop[..., 0], src[..., 0], atol=2e-3)
    np.testing.assert_allclose(crop[..., 1], src[..., 1], atol=2e-3)
    np.testing.assert_allclose(b + L @ [16, 16], roi.centre)  # the crop centre is the ROI centre
    level = Roi.around(np.array([[0.0, 0.0], [10.0, 10.0]]), np.array([0.0, 0.0]),
                       np.array([1.0, 1.0]))  # eyes going down-right: rotate by +45 degrees
    assert level.angle == pytest.approx(np.pi / 4)
    assert level.size == pytest.approx(15.0)


def test_smooth_tracks():
    rng = np.random.default_rng(0)
    F = 60
    present = np.ones(F, bool)
    present[30] = False
    truth = np.where(np.arange(F)[:, None, None] < 30, 1.0, 5.0) * np.ones((F, 3, 2))
    noisy = truth + rng.normal(0, 0.5, truth.shape)
    smooth = smooth_tracks(noisy, present, sigma=2.0)
    assert np.abs(smooth - truth)[present].std() < 0.6 * np.abs(noisy - truth)[present].std()
    const = smooth_tracks(truth, present, 3.0)
    np.testing.assert_allclose(const[present], truth[present])  # never bridges the gap
    np.testing.assert_array_equal(smooth_tracks(noisy, present, 0.0), noisy)
    with pytest.raises(ConfigError, match="sigma"):
        smooth_tracks(noisy, present, -1.0)
    with pytest.raises(InputError, match="present"):
        smooth_tracks(noisy, present[:5], 1.0)


def test_track_collect_records_skipped_frames():
    layout = LandmarkLayout("t", np.zeros((4, 3)), np.array([0, 1, 2]))
    res = lambda v: LandmarkResult(np.full((4, 2), v), 0.9)
    track = LandmarkTrack.collect([(0, res(1.0)), (1, None), (2, res(2.0)), (3, None)],
                                  (10, 20), layout)
    np.testing.assert_array_equal(track.frame_ids, [0, 2])
    assert track.skipped == [1, 3] and track.points_3d is None
    np.testing.assert_allclose(track.points_2d[1], 2.0)
    with pytest.raises(InputError, match="no face found in any of the 2 frames of clip.mp4"):
        LandmarkTrack.collect([(0, None), (1, None)], (10, 20), layout, source="clip.mp4")


def test_landmarker_file_errors(tmp_path):
    from framework.data.landmarks.mediapipe import MediaPipeLandmarks

    with pytest.raises(InputError, match="does not exist"):
        MediaPipeLandmarks(tmp_path / "none.task")
    (tmp_path / "bad.task").write_bytes(b"not a zip")
    with pytest.raises(InputError, match="not a .task bundle"):
        MediaPipeLandmarks(tmp_path / "bad.task")
    with pytest.raises(ConfigError, match="min_detection_confidence"):
        MediaPipeLandmarks(tmp_path / "bad.task", min_detection_confidence=2.0)


@needs_data
def test_canonical_face_is_in_the_head_frame():
    from framework.data.landmarks.mediapipe import canonical_face

    face = canonical_face(BUNDLE)
    p = face.points
    assert p.shape == (478, 3) and np.isnan(p[468:]).all() and np.isfinite(p[:468]).all()
    assert p[4, 2] == pytest.approx(-0.11)  # nose tip in front (negative z)
    assert p[[33, 263], 1].mean() == pytest.approx(0.0, abs=1e-12)  # origin at eye height
    assert p[33, 0] < 0 < p[263, 0]  # subject's right eye on the viewer's left (x right)
    assert p[10, 1] < 0 < p[152, 1]  # forehead up (y down), chin down
    assert 0.08 < np.linalg.norm(p[33] - p[263]) < 0.1  # outer eye corners ~9 cm apart
    assert len(face.stable) >= 20 and (face.weights > 0).all()


@needs_data
def test_real_clip_every_frame_has_a_plausible_face():
    from framework.data.landmarks.mediapipe import BLENDSHAPE_NAMES, MediaPipeLandmarks
    from framework.data.video import read_frames

    frames = read_frames(DATA / "single_face.mp4")
    lm = MediaPipeLandmarks(BUNDLE)
    results = [lm.detect(f.image) for f in frames]
    assert all(r is not None for r in results), "a frame of single_face.mp4 lost the face"
    for r in results:
        p = r.points_2d
        assert p.shape == (478, 2) and r.confidence > 0.9
        assert p[33, 0] < p[1, 0] < p[263, 0]  # eyes either side of the nose tip
        assert p[10, 1] < p[1, 1] < p[152, 1]  # forehead above nose above chin
        assert 100 < np.ptp(p[:, 0]) < 300 and (p > 0).all() and (p[:, 0] < 640).all()
    smile = BLENDSHAPE_NAMES.index("mouthSmileLeft")
    assert results[40].blendshapes[smile] > 0.5 > results[0].blendshapes[smile]
    fresh = MediaPipeLandmarks(BUNDLE, tracking=False).detect(frames[40].image)
    assert np.median(np.linalg.norm(fresh.points_2d - results[40].points_2d, axis=1)) < 2.0
    assert lm.layout.name == "mediapipe-478" and lm.layout.num_landmarks == 478
    with pytest.raises(InputError, match="RGB uint8"):
        lm.detect(frames[0].image[..., 0])


@needs_data
def test_no_face_clip_finds_nothing():
    from framework.data.landmarks.mediapipe import MediaPipeLandmarks
    from framework.data.video import read_frames

    lm = MediaPipeLandmarks(BUNDLE)
    frames = read_frames(DATA / "no_face.mp4", stride=8)
    results = [(f.index, lm.detect(f.image)) for f in frames]
    assert all(r is None for _, r in results)
    with pytest.raises(InputError, match="no face found"):
        LandmarkTrack.collect(results, frames[0].image.shape[:2], lm.layout, "no_face.mp4")
