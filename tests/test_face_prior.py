"""The face-surface prior (framework/training/face_prior.py): the loss against a direct
evaluation, and the depth maps against the canonical mesh they are cast on."""

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from framework.training.face_prior import face_depth_loss, face_depth_maps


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


def test_depth_maps_hit_the_canonical_face_where_it_is(tmp_path):
    pytest.importorskip("ai_edge_litert")
    from framework.data.face_model import FaceModel
    from framework.data.landmarks.mediapipe import packaged_face_triangles
    from framework.data.models import FACE_LANDMARKER, packaged_model
    from framework.data.landmarks.mediapipe import canonical_face
    from framework.geometry.cameras import intrinsics_from_fov, look_at

    path, _ = packaged_model(FACE_LANDMARKER)
    face = canonical_face(path)
    points = np.nan_to_num(face.points)
    model = FaceModel(mean=points, expression_basis=np.zeros((1, 478, 3)),
                      stable=face.stable, layout="mediapipe-478")
    model_path = tmp_path / "face_model.npz"
    model.save(model_path)
    eye, nose = np.array([0.0, 0.0, -0.5]), points[4]
    c2h = look_at(eye, nose)
    K = intrinsics_from_fov(30.0, 32, 32)
    dataset = SimpleNamespace(face_model_path=model_path, image_size=(32, 32),
                              cameras=lambda split: c2h[None], intrinsics=lambda split: K[None],
                              expressions=lambda split: np.zeros((1, 1)))
    maps = face_depth_maps(dataset)
    assert maps.shape == (1, 32, 32)
    centre = maps[0, 15:17, 15:17]
    assert np.isfinite(centre).all()
    assert centre.min() == pytest.approx(np.linalg.norm(nose - eye), abs=0.004)
    assert np.isnan(maps[0, 0, 0])  # the corner ray passes beside the face
    assert len(packaged_face_triangles()) > 800
