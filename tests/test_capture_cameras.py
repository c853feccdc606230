"""Cameras from the capture path agree with the truth where the field needs them to (issue 19).

The synthetic head's landmarks are handed to the clip-built face model and the pose fit in
MediaPipe's own format (image pixels + relative depth in pixel units), so what is tested is the
pipeline's conventions, not MediaPipe's accuracy on a procedural face (bench/capture_cameras.py
runs the real MediaPipe on a rendered video of it).
"""

from dataclasses import replace

import numpy as np
import pytest

from framework.core import registry
from framework.geometry.camera_agreement import camera_agreement
from framework.geometry.rigid import invert_rigid


@pytest.fixture(scope="module")
def turning_clip():
    from framework.data.synthetic import SyntheticConfig, generate_clip

    return generate_clip(SyntheticConfig(num_frames=24, yaw_range=40.0))


def _mediapipe_format(track, K):
    """``points_3d`` as MediaPipe gives them: pixels, and depth relative to the face's mean
    in the same pixel units (larger = farther)."""
    cam = track.points_3d
    mean_depth = cam[..., 2].mean(1, keepdims=True)
    rel = (cam[..., 2] - mean_depth) * K[0, 0] / mean_depth
    return replace(track, points_3d=np.concatenate([track.points_2d, rel[..., None]], -1))


def _fit(track, K):
    from framework.core.discovery import load_plugins

    load_plugins()
    estimator = registry.build("pose", {"name": "threedmm"}, where="pose")
    return np.stack([o.head_to_camera for o in estimator.fit(track, K).observations])


def test_unprojected_mediapipe_landmarks_give_the_true_relative_motion(turning_clip):
    from framework.data.landmarks.synthetic_landmarks import SyntheticLandmarks

    K = turning_clip.intrinsics
    pixels = _mediapipe_format(SyntheticLandmarks(turning_clip).track(), K)
    truth = turning_clip.head_to_camera
    lifted = camera_agreement(_fit(pixels.unprojected(K), K), truth)
    assert lifted["true_rotation_span_deg"] > 40
    assert lifted["relative_rotation_error_deg_max"] < 0.5
    assert lifted["translation_error_mm_mean"] < 2.0
    assert lifted["head_frame_scale"] == pytest.approx(1.0, abs=0.01)
    # the face model built from the pixels themselves bakes perspective into its shape
    raw = camera_agreement(_fit(pixels, K), truth)
    assert raw["relative_rotation_error_deg_max"] > 2.0


def test_unprojection_recovers_camera_frame_points(turning_clip):
    from framework.data.landmarks.synthetic_landmarks import SyntheticLandmarks

    K = turning_clip.intrinsics
    track = SyntheticLandmarks(turning_clip).track()
    lifted = _mediapipe_format(track, K).unprojected(K).points_3d
    # exact up to the per-frame scale the reference fixes (the true neutral face here)
    err = np.linalg.norm(lifted - track.points_3d, axis=-1)
    assert np.median(err) < 2e-3  # metres, at 0.5 m from the camera


def test_camera_agreement_is_blind_to_the_head_frame_and_sees_a_turn():
    rng = np.random.default_rng(0)
    from scipy.spatial.transform import Rotation

    true = np.tile(np.eye(4), (5, 1, 1))
    true[:, :3, :3] = Rotation.from_euler("y", np.linspace(-30, 30, 5)[:, None], degrees=True).as_matrix()
    true[:, :3, 3] = [0.0, 0.0, 0.5]
    offset = np.eye(4)
    offset[:3, :3] = Rotation.from_rotvec(rng.normal(size=3) * 0.3).as_matrix()
    offset[:3, 3] = [0.01, -0.02, 0.03]
    shifted = true @ offset  # another head frame: the same cameras for the field
    same = camera_agreement(shifted, true)
    assert same["relative_rotation_error_deg_max"] < 1e-4
    assert same["rotation_error_deg_mean"] < 1e-4 and same["translation_error_mm_mean"] < 1e-6
    wrong = shifted.copy()
    wrong[2, :3, :3] = Rotation.from_euler("y", 5, degrees=True).as_matrix() @ wrong[2, :3, :3]
    assert camera_agreement(wrong, true)["relative_rotation_error_deg_max"] == \
        pytest.approx(5.0, abs=1e-4)
