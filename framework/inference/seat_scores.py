"""How well the avatar serves the table's other seats, scored from a monocular clip (issue 19).

A clip has no ground truth from the seats, so three proxies, each of which counts only with
the others and with the seat images themselves:

- **capture coverage**: the head yaw/pitch range the clip's cameras cover (head frame,
  docs/capture.md: yaw = atan2(x, -z) of the camera centre, 0 = frontal, positive = the
  camera towards the head's +x, i.e. the viewer's right). A seat beyond it is extrapolated.
- **seat yaw**: the angle of each seat of the round table about the head, on the same scale
  (``render.seats`` seats on a circle: for 6, the others sit at +-60, +-30 and 0 degrees).
- **geometry at the seats**: for each seat, the median |rendered expected depth - fitted face
  model depth| at the face-model landmarks the seat sees, in mm (no ground truth needed; a
  landmark counts as seen when its outward direction from the face's centre is within 75
  degrees of the direction to the seat and it lands inside the view on the avatar).
"""

from __future__ import annotations

import math
from typing import Dict, List, Sequence, Tuple

import numpy as np
import torch

from framework.geometry.cameras import camera_angles

#: a landmark is seen from a seat when its outward direction is within this angle of it.
VISIBLE_DEG = 75.0
#: seats within this margin of the covered yaw range are not called extrapolated.
COVERAGE_MARGIN_DEG = 5.0


def coverage(cameras: np.ndarray) -> Dict[str, float]:
    """The yaw and pitch range covered by a clip's cameras ``[F, 4, 4]`` (head frame)."""
    yaw, pitch = camera_angles(cameras)
    return {"coverage_yaw_min_deg": float(yaw.min()), "coverage_yaw_max_deg": float(yaw.max()),
            "coverage_yaw_deg": float(yaw.max() - yaw.min()),
            "coverage_pitch_min_deg": float(pitch.min()),
            "coverage_pitch_max_deg": float(pitch.max())}


def extrapolated_seats(covered: Dict[str, float], seat_cameras: Sequence[np.ndarray]
                       ) -> List[Tuple[int, float]]:
    """``(seat number, yaw)`` of each seat outside the covered yaw range (plus a margin)."""
    lo = covered["coverage_yaw_min_deg"] - COVERAGE_MARGIN_DEG
    hi = covered["coverage_yaw_max_deg"] + COVERAGE_MARGIN_DEG
    yaws, _ = camera_angles(np.stack(seat_cameras))
    return [(k, float(y)) for k, y in enumerate(yaws, start=1) if not lo <= y <= hi]


def coverage_warning(covered: Dict[str, float], seat_cameras: Sequence[np.ndarray]) -> str:
    """The line printed when seats lie beyond the clip's yaw range ('' when none does)."""
    outside = extrapolated_seats(covered, seat_cameras)
    if not outside:
        return ""
    seats = ", ".join(f"{k} ({y:+.0f} deg)" for k, y in outside)
    return (f"warning: this clip covers {covered['coverage_yaw_min_deg']:+.1f} to "
            f"{covered['coverage_yaw_max_deg']:+.1f} deg of head yaw; seats {seats} are "
            "extrapolated: record the clip turning the head towards them")


@torch.no_grad()
def seat_depth_errors(renderer, frame, landmarks: np.ndarray,
                      seats: Sequence[Tuple[np.ndarray, np.ndarray]], size: int,
                      device="cpu") -> List[float]:
    """Per seat, the median |rendered depth - landmark depth| (mm) at the face-model
    ``landmarks [L, 3]`` (head frame) the seat sees; NaN for a seat that sees none."""
    from framework.geometry.cameras import project_points
    from framework.geometry.rigid import invert_rigid

    pts = np.asarray(landmarks, np.float64)
    outward = pts - pts.mean(0)
    outward /= np.linalg.norm(outward, axis=1, keepdims=True) + 1e-12
    errors = []
    for K, c2h in seats:
        centre = np.asarray(c2h)[:3, 3]
        to_seat = centre - pts
        to_seat /= np.linalg.norm(to_seat, axis=1, keepdims=True)
        facing = (outward * to_seat).sum(1) > math.cos(math.radians(VISIBLE_DEG))
        uv, _ = project_points(K, np.asarray(invert_rigid(c2h)), pts)
        uv = np.asarray(uv)
        inside = facing & (uv[:, 0] >= 0) & (uv[:, 0] < size) & (uv[:, 1] >= 0) & \
            (uv[:, 1] < size)
        out = renderer.render_view(torch.as_tensor(K, dtype=torch.float32, device=device),
                                   torch.as_tensor(c2h, dtype=torch.float32, device=device),
                                   size, size, frame)
        col, row = uv[inside, 0].astype(int), uv[inside, 1].astype(int)
        opaque = out["opacity"][row, col].cpu().numpy() > 0.5
        rendered = out["depth"][row, col].cpu().numpy()[opaque]
        distance = np.linalg.norm(pts[inside][opaque] - centre, axis=1)
        # the renderer's depth is the distance along the unit ray
        errors.append(1e3 * float(np.median(np.abs(rendered - distance)))
                      if len(distance) else float("nan"))
    return errors


def score_seats(avatar, renderer, dataset, render_opts) -> Tuple[Dict[str, float], str]:
    """Coverage, seat yaws and the seats' depth error for ``task=evaluate`` and the main job:
    ``(metrics, coverage warning or '')``. The seats are the table ``render.*`` draws."""
    from framework.data.face_model import FaceModel
    from framework.geometry.cameras import table_seats

    seats = table_seats(render_opts, render_opts.size)
    covered = coverage(dataset.cameras("train"))
    metrics = dict(covered)
    yaws, _ = camera_angles(np.stack([c2h for _, c2h in seats]))
    metrics.update({f"seat_{k}_yaw_deg": float(y) for k, y in enumerate(yaws, start=1)})
    metrics["seats_extrapolated"] = float(len(extrapolated_seats(covered,
                                                                  [c for _, c in seats])))
    if dataset.face_model_path is not None:
        model = FaceModel.load(dataset.face_model_path)
        val = dataset.expressions("val")
        code = val[0] if len(val) else dataset.expressions("train")[0]
        frame = renderer.prepare(avatar.normalise(
            torch.as_tensor(code, dtype=torch.float32, device=avatar.device)))
        # blendshape scores are not the model's coefficients: its neutral shape then
        shape = model.shape(code) if dataset.code_source == "fit" else model.shape()
        errors = seat_depth_errors(renderer, frame, shape, seats, render_opts.size,
                                   avatar.device)
        metrics.update({f"seat_{k}_depth_error_mm": e for k, e in enumerate(errors, start=1)})
        finite = [e for e in errors if math.isfinite(e)]
        metrics["seat_depth_error_mm_max"] = max(finite) if finite else float("nan")
    return metrics, coverage_warning(covered, [c for _, c in seats])
