"""The face-surface prior (framework/training/face_prior.py): the loss against a direct
evaluation, and the depth maps against the canonical mesh they are cast on."""

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from framework.training.face_prior import (SeatDepthRays, face_depth_loss, face_depth_maps,
                                           turned_cameras)


def test_face_depth_loss_is_the_weight_mass_beyond_the_tolerance():
    weights = torch.tensor([0.2, 0.5, 0.3, 0.9, 0.1], requires_grad=True)
    t = torch.tensor([0.50, 0.51, 0.53, 0.40, 0.60])
    ray = torch.tensor([0, 0, 0, 1, 2])
    target = torch.tensor([0.51, float("nan"), 0.59])
    tol = 0.01
    loss = face_depth_loss(weights, t, ray, target, tol)
    # ray 0: |0.50-0.51|=0.01 -> 0, 0.51 -> 0, |0.53-0.51|=0.02 -> (0.01/0.01)^2 = 1 * 0.3;
    # ray 1: no target; ray 2: |0.60-0.59| = 0.01 -> 0. Mean over the 2 rays with a target.
    assert loss.item() == pytest.approx(0.3 / 2, rel=1e-5)
    loss.backward()
    assert weights.grad.tolist() == pytest.approx([0, 0, 0.5, 0, 0], abs=1e-5)
    assert face_depth_loss(weights, t, ray, torch.full((3,), float("nan")), tol).item() == 0.0


def _canonical_face_dataset(tmp_path, frames: int = 1, size: int = 32):
    """A dataset-like view of MediaPipe's canonical face seen from 0.5 m in front of its nose:
    ``(dataset, eye, nose)``."""
    pytest.importorskip("ai_edge_litert")
    from framework.data.face_model import FaceModel
    from framework.data.landmarks.mediapipe import canonical_face
    from framework.data.models import FACE_LANDMARKER, packaged_model
    from framework.geometry.cameras import intrinsics_from_fov, look_at

    path, _ = packaged_model(FACE_LANDMARKER)
    face = canonical_face(path)
    points = np.nan_to_num(face.points)
    model = FaceModel(mean=points, expression_basis=np.zeros((1, 478, 3)),
                      stable=face.stable, layout="mediapipe-478")
    model_path = tmp_path / "face_model.npz"
    model.save(model_path)
    eye, nose = np.array([0.0, 0.0, -0.5]), points[4]
    c2h = np.repeat(look_at(eye, nose)[None], frames, 0)
    K = np.repeat(intrinsics_from_fov(30.0, size, size)[None], frames, 0)
    dataset = SimpleNamespace(face_model_path=model_path, image_size=(size, size),
                              cameras=lambda split: c2h, intrinsics=lambda split: K,
                              expressions=lambda split: np.zeros((frames, 1)))
    return dataset, eye, nose


def test_depth_maps_hit_the_canonical_face_where_it_is(tmp_path):
    from framework.data.landmarks.mediapipe import packaged_face_triangles

    dataset, eye, nose = _canonical_face_dataset(tmp_path)
    maps = face_depth_maps(dataset)
    assert maps.shape == (1, 32, 32)
    centre = maps[0, 15:17, 15:17]
    assert np.isfinite(centre).all()
    assert centre.min() == pytest.approx(np.linalg.norm(nose - eye), abs=0.004)
    assert np.isnan(maps[0, 0, 0])  # the corner ray passes beside the face
    assert len(packaged_face_triangles()) > 800


def test_turned_cameras_circle_the_head_about_its_vertical_axis():
    from framework.geometry.cameras import look_at

    c2h = look_at(np.array([0.0, -0.1, -0.5]), np.zeros(3))[None]
    np.testing.assert_allclose(turned_cameras(c2h, 0.0), c2h, atol=1e-12)
    np.testing.assert_allclose(turned_cameras(turned_cameras(c2h, 35.0), -35.0), c2h, atol=1e-12)
    side = turned_cameras(c2h, 90.0)[0]
    np.testing.assert_allclose(side[:3, :3] @ side[:3, :3].T, np.eye(3), atol=1e-12)
    # same height and distance, now on the head's side, still looking at its centre
    np.testing.assert_allclose(side[:3, 3], [-0.5, -0.1, 0.0], atol=1e-12)
    np.testing.assert_allclose(side[:3, :3] @ c2h[0, :3, :3].T @ c2h[0, :3, 3],
                               side[:3, 3], atol=1e-12)


def test_seat_rays_hit_the_face_model_at_their_depth_from_the_turned_cameras(tmp_path):
    from framework.data.landmarks.mediapipe import packaged_face_triangles
    from framework.data.face_model import FaceModel
    from framework.data.raycast import intersector

    dataset, eye, _ = _canonical_face_dataset(tmp_path, frames=2)
    aabb = torch.tensor([-0.3, -0.3, -0.3, 0.3, 0.3, 0.3])
    codes = torch.arange(2.0)[:, None]
    seats = SeatDepthRays(dataset, [-40.0, 40.0], codes, aabb, seed=0)
    rays, ray_codes, depth = seats.sample(300, torch.tensor([1]))
    assert (ray_codes == 1).all()  # only the asked frame's rays, with its code
    o = rays.origins.double().numpy()
    d = rays.directions.double().numpy()
    vertices = FaceModel.load(dataset.face_model_path).shape(np.zeros(1))[:468]
    _, idx, loc = intersector(vertices, packaged_face_triangles()).intersects_id(
        o, d, multiple_hits=False, return_locations=True)
    assert len(idx) == len(o)  # every drawn ray hits the face model ...
    t = np.einsum("ij,ij->i", loc - o[idx], d[idx])
    np.testing.assert_allclose(t, depth.double().numpy()[idx], atol=1e-4)  # ... at its depth
    # from the turned cameras: 0.5 m from the head's centre, 40 degrees to either side
    yaw = np.degrees(np.arctan2(-o[:, 0], -o[:, 2]))
    assert set(np.round(np.abs(yaw)).astype(int)) == {40}
    np.testing.assert_allclose(np.linalg.norm(o[:, [0, 2]], axis=1), 0.5, atol=1e-5)


def test_seats_beyond_the_side_are_refused():
    """A camera turned past 90 degrees sees the face mesh from behind (the open surface is hit
    from inside): no prior there, refused in one line."""
    from framework.core.config import TrainConfig
    from framework.core.errors import ConfigError

    with pytest.raises(ConfigError, match=r"train.face_prior_seats=\[30, 100\]: must be a list"):
        TrainConfig(face_prior_seats=[30, 100])
    with pytest.raises(ConfigError, match="train.face_prior_seat_rays=0"):
        TrainConfig(face_prior_seat_rays=0)
