"""The thesis' pose error correction: re-align each frame's stable landmarks by SVD (Kabsch).

A pose estimate ``T_t`` (head -> camera) carries some error: the stable landmarks (forehead,
nose bridge, temples, ears -- points that do not move with expression) seen in the image do not
land exactly on the canonical face when brought into the head frame. Per frame:

1. lift the observed 2-D stable landmarks to 3-D on their camera rays, at the depth the fitted
   model gives them (:func:`lift_landmarks`);
2. bring them into the head frame with ``camera_to_head = T_t^-1``;
3. find the rigid ``E_t`` that best aligns them onto the canonical stable points (Kabsch, with
   the reflection case and degenerate sets handled by ``framework.geometry.rigid.kabsch``);
4. store the camera ``E_t @ camera_to_head``.

The residuals before and after (RMS distance, metres) are reported per frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from framework.core.errors import InputError
from framework.geometry.rigid import invert_rigid, kabsch, transform_points


@dataclass
class Correction:
    camera_to_head: np.ndarray  # [F, 4, 4] corrected
    correction: np.ndarray  # [F, 4, 4] E_t (head frame -> head frame)
    residual_before: np.ndarray  # [F] metres
    residual_after: np.ndarray  # [F] metres


def lift_landmarks(landmarks_2d, intrinsics, head_to_camera, model_points) -> np.ndarray:
    """Camera-frame 3-D points ``[F, N, 3]`` on the rays of ``landmarks_2d [F, N, 2]`` at the
    depth of ``model_points [F, N, 3]`` (head frame) under ``head_to_camera [F, 4, 4]``."""
    uv = np.asarray(landmarks_2d, np.float64)
    K = np.broadcast_to(np.asarray(intrinsics, np.float64), uv.shape[:1] + (3, 3))
    depth = transform_points(np.asarray(head_to_camera, np.float64),
                             np.asarray(model_points, np.float64))[..., 2]
    if (depth <= 0).any():
        raise InputError("pose correction: a fitted landmark lies behind the camera")
    homog = np.concatenate([uv, np.ones(uv.shape[:-1] + (1,))], -1)
    rays = homog @ np.linalg.inv(K).transpose(0, 2, 1)  # z = 1
    return rays * depth[..., None]


def correct_poses(camera_to_head, observed_camera, canonical,
                  weights: Optional[np.ndarray] = None) -> Correction:
    """Kabsch-correct cameras ``[F, 4, 4]`` from observed stable points ``[F, S, 3]`` (camera
    frame) and their canonical positions ``[S, 3]`` (head frame)."""
    c2h = np.asarray(camera_to_head, np.float64)
    obs = np.asarray(observed_camera, np.float64)
    canon = np.asarray(canonical, np.float64)
    if obs.ndim != 3 or c2h.shape != (obs.shape[0], 4, 4) or canon.shape != obs.shape[1:]:
        raise InputError(f"pose correction: cameras [F, 4, 4], observed [F, S, 3] and canonical "
                         f"[S, 3] expected, got {list(c2h.shape)}, {list(obs.shape)}, "
                         f"{list(canon.shape)}")
    in_head = transform_points(c2h, obs)
    target = np.repeat(canon[None], len(obs), 0)
    w = None if weights is None else np.repeat(np.reshape(weights, (1, -1)), len(obs), 0)
    E, rms_after = kabsch(in_head, target, weights=w)
    wn = np.ones(canon.shape[0]) if weights is None else np.asarray(weights, np.float64)
    wn = wn / wn.sum()
    rms_before = np.sqrt(((in_head - canon) ** 2).sum(-1) @ wn)
    return Correction(E @ c2h, E, rms_before, rms_after)


def correct_observations(observations, face_model) -> Correction:
    """Correct a clip of ``FaceObservation`` s fitted with ``face_model`` (stable points, weights
    and canonical positions from the model's identity shape)."""
    if not observations:
        raise InputError("pose correction: no frames to correct")
    stable = face_model.stable
    T = np.stack([o.head_to_camera for o in observations])
    shapes = np.stack([face_model.shape(o.expression)[stable] for o in observations])
    observed = lift_landmarks(np.stack([o.landmarks_2d[stable] for o in observations]),
                              np.stack([o.intrinsics for o in observations]), T, shapes)
    return correct_poses(invert_rigid(T), observed, face_model.identity_shape()[stable],
                         weights=face_model.stable_weights)


def plot_residuals(path: "str | Path", frame_ids, before, after) -> None:
    """PNG of per-frame residuals before/after correction, in millimetres."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from framework.core.io import atomic_path

    fig, ax = plt.subplots(figsize=(7, 3), dpi=100)
    ax.plot(frame_ids, 1e3 * np.asarray(before), label=f"before (mean {1e3 * np.mean(before):.2f} mm)")
    ax.plot(frame_ids, 1e3 * np.asarray(after), label=f"after (mean {1e3 * np.mean(after):.2f} mm)")
    ax.set_xlabel("frame")
    ax.set_ylabel("stable-landmark RMS (mm)")
    ax.set_title("pose correction residuals")
    ax.legend()
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
