"""Pose estimators (landmark, threedmm), the face model file, and the SVD pose correction.

A procedural face model (points on the front of an ellipsoid, a few stable, a random expression
basis on the others) gives exact ground truth without any data file.
"""

import numpy as np
import pytest

from framework.core import registry
from framework.data.face_model import FaceModel
from framework.data.landmarks import LandmarkLayout, LandmarkTrack
from framework.core.errors import ConfigError, InputError
from framework.geometry.cameras import intrinsics_from_fov, project_points
from framework.geometry.correction import correct_observations, correct_poses, lift_landmarks
from framework.geometry.rigid import invert_rigid, make_rigid, rotation_angle_deg

import plugins.pose.landmark  # noqa: F401  (registers)
import plugins.pose.threedmm  # noqa: F401

HEAD = 0.2  # metres: "1% of head size" below is 2 mm
K = intrinsics_from_fov(60.0, 640, 480)  # a webcam: the face spans ~170 px


def _rotation(angles):
    import cv2

    return cv2.Rodrigues(np.asarray(angles, np.float64))[0]


def _face_model(seed=0, L=70, C=4) -> FaceModel:
    rng = np.random.default_rng(seed)
    theta = rng.uniform(-1.2, 1.2, L)  # around the face
    phi = rng.uniform(-0.9, 0.9, L)
    mean = np.stack([0.075 * np.sin(theta) * np.cos(phi), 0.1 * np.sin(phi),
                     -0.11 * np.cos(theta) * np.cos(phi)], 1)
    stable = np.sort(rng.choice(L, 14, replace=False))
    basis = rng.normal(0.0, 0.004, (C, L, 3))
    basis[:, stable] = 0.0
    return FaceModel(mean=mean, expression_basis=basis, stable=stable, layout="test")


def _clip(model: FaceModel, F=40, noise_px=0.0, seed=1):
    """Smooth head motion (yaw up to 40 deg, pitch 20), codes, projected landmarks."""
    rng = np.random.default_rng(seed)
    k = np.arange(F)
    angles = np.stack([np.deg2rad(20) * np.sin(k / 5.0), np.deg2rad(40) * np.sin(k / 8.0),
                       np.deg2rad(5) * np.sin(k / 3.0)], 1)
    T = np.stack([make_rigid(_rotation(a), [0.03 * np.sin(i / 6.0), 0.01, 0.5 + 0.05 * np.cos(i / 7.0)])
                  for i, a in zip(k, angles)])
    codes = np.stack([1.5 * np.sin(k / p + p) for p in (2.0, 3.3, 4.1, 5.7)[:model.expression_dim]], 1)
    shapes = model.shape(codes)
    uv = np.stack([project_points(K, t, s)[0] for t, s in zip(T, shapes)])
    uv = uv + rng.normal(0.0, noise_px, uv.shape)
    cam = np.stack([s @ t[:3, :3].T + t[:3, 3] for t, s in zip(T, shapes)])
    return T, codes, uv, cam


def _errors(obs, T):
    rot = np.array([rotation_angle_deg(o.head_to_camera, t) for o, t in zip(obs, T)])
    trans = np.array([np.linalg.norm(o.head_to_camera[:3, 3] - t[:3, 3]) for o, t in zip(obs, T)])
    return rot, trans


def _track(model, uv, cam=None):
    layout = LandmarkLayout("test", model.mean, model.stable)
    return LandmarkTrack(np.arange(len(uv)), uv, np.ones(len(uv)), (480, 640), layout, points_3d=cam)


def _fast_threedmm(model=None, **overrides):
    cfg = {"name": "threedmm", "iterations": 40, **overrides}
    return registry.build("pose", cfg, face_model=model)


def test_landmark_recovers_noise_free_pose_and_code():
    model = _face_model()
    T, codes, uv, _ = _clip(model, F=12)
    est = registry.build("pose", "landmark", face_model=model)
    obs = [est.estimate(p, K) for p in uv]
    rot, trans = _errors(obs, T)
    assert rot.max() < 1e-4 and trans.max() < 1e-6
    assert np.abs(np.stack([o.expression for o in obs]) - codes).max() < 0.05  # ridge bias only
    assert obs[0].extras["rms_px"] < 0.05
    assert est.estimate(None, K) is None


@pytest.mark.parametrize("name", ["landmark", "threedmm"])
def test_estimators_degrade_gracefully_with_noise(name):
    model = _face_model()
    T, _, uv, _ = _clip(model, F=30, noise_px=1.0)
    est = registry.build("pose", name, face_model=model) if name == "landmark" \
        else _fast_threedmm(model)
    obs = est.fit(_track(model, uv), K).observations if name == "threedmm" \
        else [est.estimate(p, K) for p in uv]
    rot, trans = _errors(obs, T)
    assert rot.mean() < 1.0 and trans.mean() < 0.01 * HEAD, (rot.mean(), trans.mean())


def test_threedmm_refines_landmark_under_noise():
    model = _face_model()
    T, codes, uv, _ = _clip(model, F=30, noise_px=1.0)
    live = registry.build("pose", "landmark", face_model=model)
    rot_l, trans_l = _errors([live.estimate(p, K) for p in uv], T)
    fit = _fast_threedmm(model).fit(_track(model, uv), K)
    rot_f, trans_f = _errors(fit.observations, T)
    assert rot_f.mean() < rot_l.mean() and trans_f.mean() < trans_l.mean()
    assert np.isfinite(fit.loss)


def test_threedmm_codes_from_own_model_correlate_with_truth_and_agree_with_landmark():
    """Model built from the clip's 3-D landmarks: its codes are a linear map of the truth."""
    truth = _face_model()
    T, codes, uv, cam = _clip(truth, F=40)
    est = _fast_threedmm(None, explained_variance=0.999)
    fit = est.fit(_track(truth, uv, cam), K)
    got = np.stack([o.expression for o in fit.observations])
    assert fit.face_model.expression_dim == truth.expression_dim
    X = np.concatenate([got, np.ones((len(got), 1))], 1)
    pred = X @ np.linalg.lstsq(X, codes, rcond=None)[0]
    corr = [np.corrcoef(pred[:, j], codes[:, j])[0, 1] for j in range(codes.shape[1])]
    assert min(corr) > 0.95, corr
    rot, trans = _errors(fit.observations, T)
    assert rot.max() < 1.0 and trans.max() < 0.01 * HEAD
    live = registry.build("pose", "landmark", face_model=fit.face_model)
    live_codes = np.stack([live.estimate(p, K).expression for p in uv])
    assert np.abs(live_codes - got).max() < 0.1 * np.abs(got).max()
    single = est.estimate(uv[3], K)
    assert np.abs(single.expression - got[3]).max() < 0.1 * np.abs(got).max()


def test_pose_errors_are_clear():
    model = _face_model()
    est = registry.build("pose", "landmark", face_model=model)
    with pytest.raises(InputError, match=r"landmarks \[70, 2\]"):
        est.estimate(np.zeros((5, 2)), K)
    bad = np.zeros((70, 2))
    bad[3, 0] = np.nan
    with pytest.raises(InputError, match="NaN"):
        est.estimate(bad, K)
    with pytest.raises(ConfigError, match="needs a face model"):
        registry.build("pose", "landmark").estimate(np.zeros((70, 2)), K)
    with pytest.raises(ConfigError, match="fov_deg"):
        registry.build("pose", {"name": "landmark", "fov_deg": 0.0})
    with pytest.raises(ConfigError, match="huber_px"):
        registry.build("pose", {"name": "threedmm", "huber_px": -1.0})
    with pytest.raises(InputError, match="no 3-D landmarks"):
        _fast_threedmm(None).fit(_track(model, np.zeros((3, 70, 2))), K)
    est = registry.build("pose", {"name": "landmark", "fov_deg": 60.0}, face_model=model)
    T, _, uv, _ = _clip(model, F=1)
    derived = est.estimate(uv[0], image_size=(480, 640))  # K from the field of view
    assert rotation_angle_deg(derived.head_to_camera, T[0]) < 1e-4


# ------------------------------------------------------------------------------- face model

def test_face_model_round_trip_and_validation(tmp_path):
    model = _face_model()
    path = tmp_path / "model.npz"
    model.save(path)
    back = FaceModel.load(path)
    for key in ("mean", "expression_basis", "stable", "stable_weights", "identity"):
        np.testing.assert_array_equal(getattr(back, key), getattr(model, key))
    assert back.layout == "test"
    e = np.array([0.5, -1.0, 0.0, 2.0])
    np.testing.assert_allclose(back.shape(e), model.mean + np.tensordot(e, model.expression_basis, 1))

    def broken(**change):
        arrays = dict(np.load(path))
        arrays.update(change)
        np.savez(tmp_path / "bad.npz", **arrays)
        return tmp_path / "bad.npz"

    with pytest.raises(InputError, match="does not exist"):
        FaceModel.load(tmp_path / "none.npz")
    (tmp_path / "junk.npz").write_bytes(b"junk")
    with pytest.raises(InputError, match="not a readable"):
        FaceModel.load(tmp_path / "junk.npz")
    with pytest.raises(InputError, match="format"):
        FaceModel.load(broken(format=np.array("bfm")))
    with pytest.raises(InputError, match="version 7"):
        FaceModel.load(broken(version=np.array(7)))
    with pytest.raises(InputError, match="'stable' indices"):
        FaceModel.load(broken(stable=np.array([0, 1, 700])))
    with pytest.raises(InputError, match="expression_basis"):
        FaceModel.load(broken(expression_basis=np.zeros((2, 69, 3))))
    nan_mean = model.mean.copy()
    nan_mean[0, 0] = np.nan
    with pytest.raises(InputError, match="'mean' contains NaN"):
        FaceModel.load(broken(mean=nan_mean))
    line = np.zeros((70, 3))
    line[:, 0] = np.arange(70)
    with pytest.raises(InputError, match="collinear"):
        FaceModel.load(broken(mean=line))


def test_face_model_from_clip_is_metric_and_in_the_head_frame():
    """Landmarks in an arbitrary similarity frame (pixels-like scale): the built mean lands on
    the reference (the true neutral face), and the basis spans the true expressions."""
    truth = _face_model()
    _, codes, _, cam = _clip(truth, F=30)
    R = _rotation([0.3, -0.2, 0.1])
    scrambled = 800.0 * cam @ R.T + [10.0, -5.0, 3.0]
    built = FaceModel.from_clip(scrambled, truth.stable, truth.mean, explained_variance=0.999)
    assert built.expression_dim == truth.expression_dim
    offset = built.mean - truth.mean  # the clip's mean code is not zero: compare its span
    mean_code = codes.mean(0)
    np.testing.assert_allclose(offset, np.tensordot(mean_code, truth.expression_basis, 1),
                               atol=1e-9)
    span_true = truth.expression_basis.reshape(truth.expression_dim, -1)
    span_built = built.expression_basis.reshape(built.expression_dim, -1)
    proj = span_built @ np.linalg.pinv(span_true) @ span_true
    np.testing.assert_allclose(proj, span_built, atol=1e-9)
    with pytest.raises(InputError, match="do not change"):
        FaceModel.from_clip(np.repeat(cam[:1], 3, 0), truth.stable, truth.mean)


# ------------------------------------------------------------------------------- correction

def test_correction_is_identity_on_exact_poses_and_reduces_noisy_residuals():
    model = _face_model()
    T, codes, uv, _ = _clip(model, F=20)
    est = registry.build("pose", "landmark", face_model=model)
    obs = [est.estimate(p, K) for p in uv]
    exact = correct_observations(obs, model)
    assert exact.residual_before.max() < 1e-6 and exact.residual_after.max() < 1e-6
    np.testing.assert_allclose(exact.correction, np.tile(np.eye(4), (20, 1, 1)), atol=1e-6)

    rng = np.random.default_rng(3)
    for o in obs:  # perturb each pose by ~1.5 deg and ~5 mm
        delta = make_rigid(_rotation(rng.normal(0, np.deg2rad(1.5), 3)), rng.normal(0, 0.005, 3))
        o.head_to_camera = o.head_to_camera @ delta
    noisy = correct_observations(obs, model)
    assert noisy.residual_after.mean() < 0.2 * noisy.residual_before.mean()
    before = np.array([rotation_angle_deg(invert_rigid(o.head_to_camera), invert_rigid(t))
                       for o, t in zip(obs, T)])
    after = np.array([rotation_angle_deg(c, invert_rigid(t))
                      for c, t in zip(noisy.camera_to_head, T)])
    assert after.mean() < 0.7 * before.mean()  # depth errors stay: lifting uses the fitted depth


def test_correction_inputs_are_checked():
    with pytest.raises(InputError, match="expected"):
        correct_poses(np.zeros((2, 4, 4)), np.zeros((3, 5, 3)), np.zeros((5, 3)))
    with pytest.raises(InputError, match="at least 3"):
        correct_poses(np.tile(np.eye(4), (1, 1, 1)), np.ones((1, 2, 3)), np.ones((2, 3)))
    collinear = np.stack([np.arange(4.0), np.zeros(4), np.zeros(4) + 1], 1)
    with pytest.raises(InputError, match="collinear"):
        correct_poses(np.eye(4)[None], collinear[None], collinear)
    with pytest.raises(InputError, match="behind the camera"):
        lift_landmarks(np.zeros((1, 3, 2)), K, np.eye(4)[None], -np.ones((1, 3, 3)))
