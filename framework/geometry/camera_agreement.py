"""Do estimated cameras agree with the truth where the field needs them to?

A field trained in a head-centred frame needs the *relative* head motion between frames to be
right: a constant offset of the whole head frame only moves the avatar, while a frame whose
rotation disagrees with the others makes one physical point two virtual ones (the thesis'
§4.3: "blurred density and color values"). So the errors here are, per frame:

- ``relative rotation``: the angle between the estimated and the true head motion from the
  reference frame, ``R_i R_0^T`` (head-to-camera, camera frame: no head-frame choice enters);
- after the estimated head frame is similarity-aligned onto the true one (Umeyama over the
  cameras' centres and axes), the absolute rotation and translation errors, and the *scale*
  of that alignment, which is the estimated face model's metric scale against the truth (a
  wrong depth scale or field of view shows up here, and in the translation error).
"""

from __future__ import annotations

from typing import Dict

import numpy as np

from framework.geometry.rigid import kabsch, rotation_angle_deg


def camera_agreement(estimated_h2c: np.ndarray, true_h2c: np.ndarray) -> Dict[str, float]:
    """Errors of estimated head-to-camera transforms ``[F, 4, 4]`` against the truth."""
    est, true = np.asarray(estimated_h2c, np.float64), np.asarray(true_h2c, np.float64)
    if est.shape != true.shape or est.ndim != 3 or est.shape[1:] != (4, 4) or len(est) < 2:
        raise ValueError(f"camera_agreement: two [F>=2, 4, 4] stacks expected, got "
                         f"{list(est.shape)} and {list(true.shape)}")
    R_est, R_true = est[:, :3, :3], true[:, :3, :3]
    rel_est = R_est @ R_est[0].T
    rel_true = R_true @ R_true[0].T
    relative = np.asarray(rotation_angle_deg(rel_est, rel_true))
    # the head frames differ by one similarity S (true = S . estimated, in the head frame):
    # align the cameras' centres and a point 0.1 m along each camera axis
    c_est = np.linalg.inv(est)
    c_true = np.linalg.inv(true)
    probe = np.array([[0, 0, 0, 1], [0.1, 0, 0, 1], [0, 0.1, 0, 1], [0, 0, 0.1, 1.0]]).T
    pts_est = (c_est @ probe)[:, :3].transpose(0, 2, 1).reshape(-1, 3)
    pts_true = (c_true @ probe)[:, :3].transpose(0, 2, 1).reshape(-1, 3)
    S, _ = kabsch(pts_est, pts_true, scale=True)
    S = np.asarray(S)
    scale = float(np.cbrt(np.linalg.det(S[:3, :3])))
    R_S = S[:3, :3] / scale
    aligned_c2h_R = R_S @ c_est[:, :3, :3]
    aligned_centres = c_est[:, :3, 3] @ S[:3, :3].T + S[:3, 3]
    absolute = np.asarray(rotation_angle_deg(aligned_c2h_R, c_true[:, :3, :3]))
    translation = np.linalg.norm(aligned_centres - c_true[:, :3, 3], axis=1)
    true_span = float(np.max(np.asarray(rotation_angle_deg(rel_true, np.eye(3)[None]))))
    return {"relative_rotation_error_deg_mean": float(relative.mean()),
            "relative_rotation_error_deg_max": float(relative.max()),
            "rotation_error_deg_mean": float(absolute.mean()),
            "translation_error_mm_mean": 1e3 * float(translation.mean()),
            "head_frame_scale": scale,
            "true_rotation_span_deg": true_span}
