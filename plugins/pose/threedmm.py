"""``pose=threedmm``: the training estimator. One identity for the clip, pose + expression per frame.

Fits the linear face model (framework/data/face_model.py) to a whole clip's 2-D landmarks by
minimising, in torch (float64, batched over frames, L-BFGS with a strong-Wolfe line search):

- a Huber loss on the reprojection residuals in pixels (robust to a few bad landmarks),
  weighted by each frame's detector confidence;
- unit-Gaussian priors on the expression and identity coefficients;
- temporal smoothness (second differences) of rotation, translation and expression over
  consecutive frames (never across a gap where frames were skipped).

The face model is either loaded (``face_model: <path.npz>``) or built from the clip's own 3-D
landmarks (``FaceModel.from_clip``: no third-party model needed). Every frame starts from the
``landmark`` estimator's answer (PnP + closed-form code), so the optimiser only refines.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional

import numpy as np
import torch

from framework.core.contracts import FaceObservation, PoseEstimator
from framework.data.face_model import FaceModel
from framework.core.errors import ConfigError, InputError
from framework.core.ranges import above, at_least, check_ranges, within
from framework.core.registry import register
from plugins.pose.landmark import (PoseConfig, camera_matrix, check_landmarks, load_face_model,
                                   observation, solve_expression, solve_pnp)


@dataclass
class ClipFit:
    """What :meth:`ThreeDMMPose.fit` returns: the model (with the clip's identity) and one
    observation per frame of the track, in order."""

    face_model: FaceModel
    observations: List[FaceObservation]
    loss: float


@register("pose", "threedmm")
class ThreeDMMPose(PoseEstimator):
    """Clip-level morphable-model fit: shared identity, per-frame pose and expression."""

    @dataclass
    class Config(PoseConfig):
        #: most expression components of a model built from the clip.
        max_components: int = 16
        #: share of the landmark variance the built model's expression basis explains.
        explained_variance: float = 0.999
        #: Huber threshold on reprojection residuals, pixels.
        huber_px: float = 2.0
        #: weight of the unit-Gaussian prior on expression codes (per frame, per channel).
        expression_prior: float = 0.01
        #: weight of the unit-Gaussian prior on identity coefficients.
        identity_prior: float = 0.1
        #: weight of the pose's temporal smoothness (squared second differences of the rotation
        #: matrix and of the translation in cm), so constant-velocity motion costs nothing.
        smooth_pose: float = 1.0
        #: weight of the expression codes' temporal smoothness (squared second differences).
        smooth_expression: float = 0.01
        #: L-BFGS iterations of the joint fit.
        iterations: int = 60

        def __post_init__(self) -> None:
            super().__post_init__()
            check_ranges("pose", self, huber_px=above(0), expression_prior=at_least(0),
                         identity_prior=at_least(0), smooth_pose=at_least(0),
                         smooth_expression=at_least(0), max_components=at_least(1),
                         explained_variance=within(0, 1, low_open=True),
                         iterations=at_least(0))

    def __init__(self, cfg: Config, face_model: "FaceModel | str | None" = None):
        self.cfg = cfg
        self.face_model = load_face_model(cfg, face_model)

    def intrinsics(self, image_size) -> np.ndarray:
        return camera_matrix(self.cfg, image_size)

    # -- clip ---------------------------------------------------------------------------------

    def fit(self, track, intrinsics=None) -> ClipFit:
        """Fit the whole :class:`LandmarkTrack`; afterwards :meth:`estimate` uses its identity."""
        if self.face_model is None:
            self.face_model = FaceModel.from_track(track, self.cfg.max_components,
                                                   self.cfg.explained_variance)
        model = self.face_model
        K = np.asarray(intrinsics, np.float64) if intrinsics is not None \
            else camera_matrix(self.cfg, track.image_size)
        pts = np.stack([check_landmarks(p, model) for p in track.points_2d])
        ids = np.asarray(track.frame_ids)
        step = np.diff(ids)
        regular = step == (step.min() if len(step) else 1)
        consecutive = regular[1:] & regular[:-1]  # [F-2]: frame t-1, t, t+1 without a gap
        T, codes, ident, loss = self._optimise(pts, K, track.confidence, consecutive,
                                               fit_identity=model.identity_dim > 0)
        model.identity = ident
        obs = [observation(model, p, K, t, c, conf)
               for p, t, c, conf in zip(pts, T, codes, track.confidence)]
        return ClipFit(model, obs, loss)

    # -- one frame ----------------------------------------------------------------------------

    def estimate(self, landmarks, intrinsics=None, image_size=None,
                 confidence: float = 1.0) -> Optional[FaceObservation]:
        """One frame with the identity frozen (after :meth:`fit`, or a loaded model)."""
        if landmarks is None:
            return None
        if self.face_model is None:
            raise ConfigError("pose=threedmm.estimate needs a face model: call fit(track) "
                              "first, pass face_model= or set pose.face_model")
        pts = check_landmarks(landmarks, self.face_model)[None]
        K = np.asarray(intrinsics, np.float64) if intrinsics is not None \
            else camera_matrix(self.cfg, image_size)
        T, codes, _, _ = self._optimise(pts, K, np.array([confidence]), np.zeros(0, bool),
                                        fit_identity=False)
        return observation(self.face_model, pts[0], K, T[0], codes[0], confidence)

    # -- the optimisation ---------------------------------------------------------------------

    def _optimise(self, pts: np.ndarray, K: np.ndarray, confidence: np.ndarray,
                  consecutive: np.ndarray, fit_identity: bool):
        from kornia.geometry.conversions import axis_angle_to_rotation_matrix

        cfg, model = self.cfg, self.face_model
        init = [solve_pnp(model, p, K) for p in pts]
        codes0 = np.stack([solve_expression(model, p, K, t, cfg.expression_ridge)
                           for p, t in zip(pts, init)])
        f64 = dict(dtype=torch.float64)
        R0 = torch.tensor(np.stack([t[:3, :3] for t in init]), **f64)
        obs = torch.tensor(pts, **f64)
        Kt = torch.tensor(K, **f64)
        w = torch.tensor(np.clip(confidence, 0.0, None), **f64)
        w = w / w.sum().clamp_min(1e-12)
        mean = torch.tensor(model.mean, **f64)
        B_exp = torch.tensor(model.expression_basis, **f64)
        B_id = torch.tensor(model.identity_basis, **f64)
        smooth = torch.tensor(consecutive, dtype=torch.bool)
        omega = torch.zeros(len(pts), 3, **f64, requires_grad=True)
        trans = torch.tensor(np.stack([t[:3, 3] for t in init]), **f64, requires_grad=True)
        code = torch.tensor(codes0, **f64, requires_grad=True)
        ident = torch.tensor(model.identity, **f64, requires_grad=fit_identity)
        params = [omega, trans, code] + ([ident] if fit_identity else [])

        def rotations():
            return axis_angle_to_rotation_matrix(omega) @ R0

        def objective():
            Rm = rotations()
            shape = mean + torch.tensordot(ident, B_id, 1) + torch.tensordot(code, B_exp, 1)
            cam = shape @ Rm.transpose(-1, -2) + trans[:, None]
            uv = cam @ Kt.T
            uv = uv[..., :2] / uv[..., 2:3]
            r = (uv - obs).norm(dim=-1)
            huber = torch.where(r < cfg.huber_px, 0.5 * r ** 2,
                                cfg.huber_px * (r - 0.5 * cfg.huber_px))
            loss = (huber.mean(-1) * w).sum()
            loss = loss + cfg.expression_prior * (code ** 2).sum(-1).mul(w).sum()
            if fit_identity:
                loss = loss + cfg.identity_prior * (ident ** 2).sum() / len(pts)
            if smooth.any():  # second differences: constant velocity is not penalised
                accel = lambda x: x[2:] - 2 * x[1:-1] + x[:-2]
                dR = accel(Rm).pow(2).sum((-1, -2))
                dt = accel(100.0 * trans).pow(2).sum(-1)
                de = accel(code).pow(2).sum(-1)
                loss = loss + (w[1:-1] * smooth * (cfg.smooth_pose * (dR + dt)
                                                   + cfg.smooth_expression * de)).sum()
            return loss

        if cfg.iterations > 0:
            opt = torch.optim.LBFGS(params, max_iter=cfg.iterations, line_search_fn="strong_wolfe",
                                    tolerance_grad=1e-12, tolerance_change=1e-14,
                                    history_size=20)

            def closure():
                opt.zero_grad()
                loss = objective()
                loss.backward()
                return loss

            opt.step(closure)
        with torch.no_grad():
            loss = float(objective())
            R = rotations().numpy()
        if not np.isfinite(loss):
            raise InputError("pose=threedmm: the fit diverged (non-finite loss); check the "
                             "intrinsics and the landmarks")
        T = np.tile(np.eye(4), (len(pts), 1, 1))
        T[:, :3, :3] = R
        T[:, :3, 3] = trans.detach().numpy()
        return T, code.detach().numpy(), ident.detach().numpy(), loss
