"""Pose fitting at extreme yaw (+-80 degrees) and with out-of-distribution expression codes
(3x the training range): finite, rigid, bounded output."""

import numpy as np
import pytest

from framework.core import registry
from framework.geometry.cameras import project_points
from framework.geometry.rigid import is_rigid, make_rigid, rotation_angle_deg
from tests.test_pose import K, _face_model, _rotation

import plugins.pose.landmark  # noqa: F401  (registers)

MODEL = _face_model()
TRAIN_RANGE = 1.5  # the codes of tests/test_pose.py's clip span [-1.5, 1.5]


def _observe(yaw_deg, code):
    T = make_rigid(_rotation([0.0, np.radians(yaw_deg), 0.0]), [0.0, 0.0, 0.5])
    uv, _ = project_points(K, T, MODEL.shape(code))
    return T, uv


@pytest.mark.parametrize("yaw", [-80.0, 80.0])
@pytest.mark.parametrize("scale", [1.0, 3.0])
def test_extreme_yaw_and_out_of_range_codes(yaw, scale):
    estimator = registry.build("pose", {"name": "landmark"}, face_model=MODEL)
    code = scale * TRAIN_RANGE * np.array([1.0, -1.0, 1.0, -1.0])
    T, uv = _observe(yaw, code)
    obs = estimator.estimate(uv, K)
    assert obs is not None and np.isfinite(obs.head_to_camera).all()
    assert np.isfinite(obs.expression).all() and is_rigid(obs.head_to_camera)
    assert rotation_angle_deg(obs.head_to_camera, T) < 5.0
    # bounded: the code never exceeds what the landmarks can justify (ridge-damped)
    assert np.abs(obs.expression).max() < 2 * np.abs(code).max()
