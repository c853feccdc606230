"""``pose=landmark``: the live estimator. PnP on the stable landmarks, then a linear expression solve.

The rigid pose comes from OpenCV ``solvePnP`` (SQPnP: global, no initial guess) of the stable
landmarks against the subject's identity shape; the expression is the closed-form, ridge-damped
least-squares code of the same expression basis the training fit used. With the pose fixed, the
projection constraint ``x - u' z = 0, y - v' z = 0`` (``u' = (u - cx) / fx``) is linear in the
code, and scaling each row by ``f / z`` makes its residual a pixel residual. No iterations: well
under a millisecond or two per frame after detection.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional

import numpy as np

from framework.core.contracts import FaceObservation, PoseEstimator
from framework.data.face_model import FaceModel
from framework.core.errors import ConfigError, InputError
from framework.core.ranges import Rule, at_least, check_ranges, optional, within
from framework.core.registry import ComponentConfig, register


#: Levenberg-Marquardt's stop: 200 steps or a step below 1e-12
REFINE = (3, 200, 1e-12)  # cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS


@dataclass
class PoseConfig(ComponentConfig):
    """Fields both pose estimators share: the camera and the face model."""

    #: horizontal field of view (degrees) of the source camera, used when ``intrinsics`` is null.
    fov_deg: float = 60.0
    #: ``[fx, fy, cx, cy]`` in pixels of the source frames; null: from ``fov_deg``.
    intrinsics: Optional[List[float]] = None
    #: a face model ``.npz`` (framework/data/face_model.py); null: built from the clip / given.
    face_model: Optional[str] = None
    #: ridge on the (unit-scaled) expression code, in px^2 per unit^2: keeps unseen modes quiet.
    expression_ridge: float = 0.1

    def __post_init__(self) -> None:
        pinhole = Rule(lambda v: len(v) == 4 and min(v[:2]) > 0,
                       "[fx, fy, cx, cy] with fx, fy > 0")
        check_ranges("pose", self, fov_deg=within(1.0, 170.0), intrinsics=optional(pinhole),
                     expression_ridge=at_least(0))


def camera_matrix(cfg: PoseConfig, image_size) -> np.ndarray:
    """``K [3, 3]`` from ``cfg.intrinsics`` or from ``cfg.fov_deg`` and ``image_size (H, W)``."""
    if cfg.intrinsics is not None:
        fx, fy, cx, cy = cfg.intrinsics
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    if image_size is None:
        raise InputError("pose: no intrinsics configured and no image size given to derive "
                         "them from the field of view")
    from framework.geometry.cameras import intrinsics_from_fov

    h, w = image_size
    return intrinsics_from_fov(cfg.fov_deg, int(w), int(h))


def load_face_model(cfg: PoseConfig, face_model: "FaceModel | str | None") -> Optional[FaceModel]:
    if isinstance(face_model, FaceModel):
        return face_model
    path = face_model if face_model is not None else cfg.face_model
    return None if path is None else FaceModel.load(path)


def check_landmarks(landmarks, model: FaceModel) -> np.ndarray:
    pts = np.asarray(landmarks, np.float64)
    if pts.shape != (model.num_landmarks, 2):
        raise InputError(f"pose: landmarks [{model.num_landmarks}, 2] expected (face model "
                         f"layout {model.layout}), got {list(pts.shape)}")
    if not np.isfinite(pts).all():
        raise InputError("pose: landmarks contain NaN or inf")
    return pts


def solve_pnp(model: FaceModel, landmarks: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Rigid ``head_to_camera [4, 4]`` from the stable landmarks (SQPnP, then LM refinement)."""
    import cv2

    obj = np.ascontiguousarray(model.identity_shape()[model.stable])
    img = np.ascontiguousarray(landmarks[model.stable])
    ok, rvec, tvec = cv2.solvePnP(obj, img, K, None, flags=cv2.SOLVEPNP_SQPNP)
    if not ok:
        raise InputError("pose: solvePnP found no pose for the stable landmarks")
    # refined to convergence (OpenCV's default stops after 20 steps, ~1e-4 deg short of the
    # minimum): the page's own solver (framework/inference/web/page/pose.js) reaches the
    # same minimum, so a browser sender and this one agree to ~1e-6
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, None, rvec, tvec, REFINE)
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rvec)[0]
    T[:3, 3] = tvec.ravel()
    return T


def solve_expression(model: FaceModel, landmarks: np.ndarray, K: np.ndarray,
                     head_to_camera: np.ndarray, ridge: float) -> np.ndarray:
    """Closed-form code ``[C]`` minimising pixel residuals (linearised in depth) + ridge."""
    R, t = head_to_camera[:3, :3], head_to_camera[:3, 3]
    q = model.identity_shape() @ R.T + t  # [L, 3] neutral face in the camera
    G = np.einsum("ab,clb->lac", R, model.expression_basis)  # [L, 3, C]
    un = (landmarks - K[:2, 2]) / np.diag(K)[:2]  # normalised image coordinates [L, 2]
    scale = np.diag(K)[:2] / np.maximum(q[:, 2:3], 1e-9)  # [L, 2]: to pixels
    A = (G[:, :2] - un[:, :, None] * G[:, 2:3]) * scale[:, :, None]  # [L, 2, C]
    b = -(q[:, :2] - un * q[:, 2:3]) * scale
    A, b = A.reshape(-1, model.expression_dim), b.reshape(-1)
    return np.linalg.solve(A.T @ A + ridge * np.eye(model.expression_dim), A.T @ b)


def observation(model: FaceModel, landmarks: np.ndarray, K: np.ndarray, T: np.ndarray,
                code: np.ndarray, confidence: float) -> FaceObservation:
    """Pack a fit with its reprojection errors (all / stable landmarks, pixels) as extras."""
    from framework.geometry.cameras import project_points

    uv, _ = project_points(K, T, model.shape(code))
    err = np.linalg.norm(uv - landmarks, axis=1)
    rms = lambda e: np.array(float(np.sqrt(np.mean(e ** 2))))
    return FaceObservation(head_to_camera=T, expression=code, landmarks_2d=landmarks,
                           intrinsics=K, confidence=float(confidence),
                           extras={"rms_px": rms(err), "stable_rms_px": rms(err[model.stable])})


@register("pose", "landmark")
class LandmarkPose(PoseEstimator):
    """Live head pose + expression: PnP on stable landmarks, closed-form expression code."""

    @dataclass
    class Config(PoseConfig):
        pass

    def __init__(self, cfg: Config, face_model: "FaceModel | str | None" = None):
        self.cfg = cfg
        self.face_model = load_face_model(cfg, face_model)

    def intrinsics(self, image_size) -> np.ndarray:
        return camera_matrix(self.cfg, image_size)

    def estimate(self, landmarks, intrinsics=None, image_size=None,
                 confidence: float = 1.0) -> Optional[FaceObservation]:
        """One frame: ``landmarks [L, 2]`` pixels (None: no face -> None)."""
        if landmarks is None:
            return None
        if self.face_model is None:
            raise ConfigError("pose=landmark needs a face model: pass face_model= (e.g. "
                              "FaceModel.load(<dataset>/face_model.npz)) or set pose.face_model")
        model = self.face_model
        pts = check_landmarks(landmarks, model)
        K = np.asarray(intrinsics, np.float64) if intrinsics is not None \
            else camera_matrix(self.cfg, image_size)
        T = solve_pnp(model, pts, K)
        code = solve_expression(model, pts, K, T, self.cfg.expression_ridge)
        return observation(model, pts, K, T, code, confidence)
