"""Capture -> dataset: a clip (real video or the synthetic head) becomes a Roundtable dataset.

The same pipeline for both sources (only where landmarks, masks and ground truth come from
differs): landmarks per frame (frames without a face are recorded and skipped) -> temporal
smoothing -> the face model (built from the clip, or loaded) -> pose (the configured
``PoseEstimator``) -> head-centred cameras (camera-to-head = inverse head-to-camera) -> SVD pose
correction -> masks -> stable crops with exact intrinsics -> frame quality (frames where
something covers the face or the pose fit is poor are recorded and excluded from training and
from the held-out scores, ``framework/data/quality.py``) -> ``write_dataset``, plus a contact
sheet (excluded frames in red, with the reason) and a residual plot. The synthetic clip adds
ground-truth novel views from the seats of a virtual round table and the true poses and
expressions. ``task=preprocess`` (framework/tasks/preprocess.py) is its config adapter.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional

import numpy as np

from framework.core.errors import ConfigError
from framework.core.ranges import above, at_least, check_ranges, within
from framework.core.registry import ComponentConfig
from framework.data.quality import Limits


@dataclass
class CaptureOptions(ComponentConfig):
    """``task=preprocess``'s options (``task.*``): the pose correction, the synthetic clip's
    novel views, the contact sheet and the frame-quality limits."""

    #: apply the SVD pose correction (residuals are reported either way).
    correction: bool = True
    #: synthetic only: ground-truth novel views (every other seat, data.seats) for every
    #: n-th frame (0: none).
    novel_every: int = 10
    #: a frame is excluded (not learnt, not scored) when a larger share of its face than
    #: this looks unlike the rest of the clip (occluded) ...
    max_appearance_change: float = Limits.appearance_change
    #: ... or of one of its eye, nose, mouth or chin regions (a hand over the mouth) ...
    max_region_change: float = Limits.region_change
    #: ... or a larger share of its landmark hull lies outside the person mask ...
    #: (1.0 turns either check off)
    max_outside_mask: float = Limits.outside_mask
    #: ... or its pose fit's RMS is more than this many times the clip's median.
    max_fit_ratio: float = Limits.fit_ratio

    def __post_init__(self) -> None:
        share = within(0, 1, low_open=True)
        check_ranges("task", self, novel_every=at_least(0), max_appearance_change=share,
                     max_region_change=share, max_outside_mask=share, max_fit_ratio=above(1))


@dataclass
class CaptureSource:
    """What each data source hands the shared pipeline."""

    track: Any  # LandmarkTrack
    intrinsics: np.ndarray  # [3, 3] of the source frames
    frames: Callable  # () -> iterator of (frame id, RGB image) in track order (ids may skip)
    mask_for: Callable  # (frame id, image, landmarks [L, 2], up [2]) -> mask uint8
    description: str
    #: the synthetic clip (ground truth: novel views, true poses and codes); None for video
    clip: Optional[Any] = None


# ------------------------------------------------------------------------------ sources

def video_source(data, estimator) -> CaptureSource:
    from framework.data.landmarks import LandmarkTrack
    from framework.data.landmarks.mediapipe import MediaPipeLandmarks
    from framework.data.masks import SelfieSegmenter, hull_mask
    from framework.data.video import VideoSource

    video = lambda progress: VideoSource(data.source, stride=data.stride, start=data.start,
                                         end=data.end, max_frames=data.max_frames,
                                         progress=progress)
    landmarker = MediaPipeLandmarks(data.landmark_model, data.min_detection_confidence,
                                    data.min_presence_confidence)
    segmenter = SelfieSegmenter(data.segmentation_model, data.mask_threshold) \
        if data.mask == "segmentation" else None
    results, size = [], None
    for frame in video(data.progress):
        size = frame.image.shape[:2]
        results.append((frame.index, landmarker.detect(frame.image)))
    track = LandmarkTrack.collect(results, size, landmarker.layout, source=str(data.source))
    if track.skipped:
        print(f"preprocess: no face in {len(track.skipped)} of {len(results)} frames "
              f"(skipped): {track.skipped[:20]}{' ...' if len(track.skipped) > 20 else ''}")
    if data.smoothing > 0:
        track = track.smoothed(data.smoothing)
    K = estimator.intrinsics(track.image_size)
    track = track.unprojected(K)
    wanted = set(track.frame_ids.tolist())

    def frames():
        for frame in video(False):
            if frame.index in wanted:
                yield frame.index, frame.image

    def mask_for(_, image, landmarks, up):
        if segmenter is not None:
            return segmenter(image)
        return hull_mask(landmarks, image.shape[:2], up, data.hull_hair, data.hull_neck,
                         data.hull_grow)

    return CaptureSource(track, K, frames, mask_for, str(data.source))


def synthetic_source(data) -> CaptureSource:
    """The synthetic head: its landmark source, GT masks, and what evaluation needs."""
    from framework.data.landmarks.synthetic_landmarks import SyntheticLandmarks
    from framework.data.synthetic import generate_clip

    clip = generate_clip(data)
    track = SyntheticLandmarks(clip).track()
    ids = track.frame_ids.tolist()
    masks = lambda i, image, lm, up: np.where(clip.masks[i], 255, 0).astype(np.uint8)
    return CaptureSource(track, np.asarray(clip.intrinsics, np.float64),
                         lambda: ((i, clip.images[i]) for i in ids), masks,
                         f"synthetic(seed={data.seed}, frames={data.num_frames})", clip)


# ----------------------------------------------------------------------------- pipeline

def capture_dataset(opts: CaptureOptions, data, estimator, out: Path, run_dir: Path,
                    config: Dict) -> Dict[str, float]:
    """Write the dataset of ``data`` (a resolved data config) to ``out``, posed by
    ``estimator``; the contact sheet, residual plot and face model go to ``run_dir``.
    ``config`` (the job's resolved config) is kept as the dataset's provenance."""
    source = synthetic_source(data) if data.name == "synthetic" \
        else video_source(data, estimator)
    provenance = {"source": source.description, "config": config}
    from framework.data.crop import crop_boxes, crop_image, crop_intrinsics_for
    from framework.data.dataset import FrameRecord, held_out_split, write_dataset
    from framework.data.face_model import FaceModel
    from framework.data.quality import (FaceUnwrap, exclusion, face_changes, frame_quality,
                                        outside_mask)
    from framework.geometry.correction import correct_observations, plot_residuals
    from framework.geometry.rigid import invert_rigid

    track, K = source.track, source.intrinsics
    fit = estimator.fit(track, K)
    if fit is not None:
        model, observations = fit.face_model, fit.observations
    else:
        if estimator.face_model is None:
            estimator.face_model = FaceModel.from_track(track)
        model = estimator.face_model
        observations = [estimator.estimate(p, K, confidence=c)
                        for p, c in zip(track.points_2d, track.confidence)]
    corr = correct_observations(observations, model)
    cameras = corr.camera_to_head if opts.correction \
        else invert_rigid(np.stack([o.head_to_camera for o in observations]))
    plot_residuals(run_dir / "correction_residuals.png", track.frame_ids,
                   corr.residual_before, corr.residual_after)

    size = data.image_size
    boxes = crop_boxes(track.points_2d, getattr(data, "crop_scale", 1.9),
                       getattr(data, "crop_shift_up", 0.12),
                       getattr(data, "crop_smoothing", 2.0))
    from framework.geometry.cameras import camera_angles

    yaw, pitch = camera_angles(cameras)
    print(f"preprocess: the clip's cameras cover head yaw {yaw.min():+.1f} to {yaw.max():+.1f} "
          f"deg, pitch {pitch.min():+.1f} to {pitch.max():+.1f} deg")
    splits = held_out_split(len(observations), data.val_fraction,
                            yaw if data.held_out == "yaw" else None)
    records: List = []
    index = {int(i): k for k, i in enumerate(track.frame_ids)}
    if data.codes == "blendshapes" and track.blendshapes is None:
        raise ConfigError("data.codes=blendshapes: the landmark source gave no blendshape "
                          "scores")
    codes = track.blendshapes if data.codes == "blendshapes" else \
        [o.expression for o in observations]
    unwrap = FaceUnwrap(np.median(track.points_2d, axis=0))
    unwrapped, outside = [], []
    for frame_id, image in source.frames():
        k = index[int(frame_id)]
        obs, box = observations[k], boxes[k]
        up = _image_up(obs, model)
        mask = source.mask_for(frame_id, image, obs.landmarks_2d, up)
        crop_mask = np.where(crop_image(mask, box, size) >= 128, 255, 0).astype(np.uint8)
        landmarks = box.to_crop(obs.landmarks_2d, size)
        unwrapped.append(unwrap(image, obs.landmarks_2d))
        outside.append(outside_mask(landmarks, crop_mask))
        records.append(FrameRecord(
            id=int(frame_id), image=crop_image(image, box, size), mask=crop_mask,
            camera_to_head=cameras[k], intrinsics=crop_intrinsics_for(K, box, size),
            expression=codes[k], landmarks_2d=landmarks,
            confidence=float(np.clip(obs.confidence, 0.0, 1.0)), split=splits[k],
            residual_before=float(corr.residual_before[k]),
            residual_after=float(corr.residual_after[k])))
    rms = np.array([float(observations[index[r.id]].extras["rms_px"]) for r in records])
    limits = Limits(opts.max_appearance_change, opts.max_region_change,
                    opts.max_outside_mask,
                    opts.max_fit_ratio)
    appearance, regions = face_changes(*(np.stack(x) for x in zip(*unwrapped)),
                                       unwrap.texel_cell)
    for rec, quality in zip(records, frame_quality(appearance, regions, outside, rms)):
        rec.quality, rec.excluded = quality, exclusion(quality, limits)
    excluded = [r for r in records if r.excluded]
    if excluded:
        print(f"preprocess: {len(excluded)} of {len(records)} frames excluded from training "
              "and scoring: " + "; ".join(f"{r.id} ({r.excluded})" for r in excluded[:10])
              + (" ..." if len(excluded) > 10 else ""))
    clip = source.clip
    aabb = clip.scene_aabb if clip is not None else model.scene_aabb()
    novel, truth = (_synthetic_extras(opts, clip, track, records, size)
                    if clip is not None else ([], None))
    model_path = run_dir / "face_model.npz"
    model.save(model_path)
    write_dataset(out, records, scene_aabb=aabb, provenance=provenance,
                  skipped_frames=track.skipped, novel_views=novel, face_model=model_path,
                  ground_truth=truth)
    _contact_sheet(run_dir / "contact_sheet.png", records, model, aabb, size, source.description)

    metrics = {"frames": len(records), "skipped_frames": len(track.skipped),
               "excluded_frames": len(excluded), "coverage_yaw_deg": float(np.ptp(yaw)),
               "expression_dim": model.expression_dim,
               "reprojection_rms_px": float(rms.mean()),
               "residual_before_mm": 1e3 * float(corr.residual_before.mean()),
               "residual_after_mm": 1e3 * float(corr.residual_after.mean())}
    if truth is not None:
        metrics.update(_ground_truth_errors(cameras, truth, records))
    return metrics


def _image_up(obs, model) -> np.ndarray:
    """The head's up direction (head-frame -y) as seen in the image, for the hull mask."""
    from framework.geometry.cameras import project_points

    centre = model.identity_shape()[model.stable].mean(0)
    pts = np.stack([centre, centre + [0.0, -0.05, 0.0]])
    uv, _ = project_points(obs.intrinsics, obs.head_to_camera, pts)
    d = uv[1] - uv[0]
    n = np.linalg.norm(d)
    return d / n if np.isfinite(n) and n > 1e-9 else np.array([0.0, -1.0])


def _synthetic_extras(opts, clip, track, records, size):
    """Ground-truth novel views (the round table's other seats) and the true poses and codes."""
    from framework.data.dataset import NovelViewRecord
    from framework.geometry.rigid import invert_rigid

    novel = []
    if opts.novel_every > 0:
        seats = clip.seat_cameras((size, size))
        for rec in records[::opts.novel_every]:
            for seat, (K_seat, c2h) in enumerate(seats, start=1):
                image, mask = clip.render_view(rec.id, K_seat, c2h, (size, size))
                novel.append(NovelViewRecord(rec.id, seat, image, mask, c2h, K_seat))
    ids = track.frame_ids
    h2c = np.asarray(clip.head_to_camera)[ids]
    truth = {"frame_ids": ids.tolist(), "head_to_camera": h2c.tolist(),
             "camera_to_head": invert_rigid(h2c).tolist(),
             "expression_names": list(clip.expression_names),
             "expression_params": np.asarray(clip.expression)[ids].tolist(),
             "landmarks_3d": np.asarray(clip.landmarks_3d)[ids].tolist(),
             "landmark_names": list(clip.landmark_set.names)}
    return novel, truth


def _ground_truth_errors(cameras, truth, records) -> Dict[str, float]:
    """Camera errors against the truth (the head frames coincide: the synthetic layout's
    reference is the true neutral head) and how linearly the codes explain the true params."""
    from framework.geometry.rigid import rotation_angle_deg

    true_c2h = np.asarray(truth["camera_to_head"])
    rot = rotation_angle_deg(cameras[:, :3, :3], true_c2h[:, :3, :3])
    trans = np.linalg.norm(cameras[:, :3, 3] - true_c2h[:, :3, 3], axis=1)
    codes = np.stack([r.expression for r in records])
    params = np.asarray(truth["expression_params"])
    X = np.concatenate([codes, np.ones((len(codes), 1))], 1)
    pred = X @ np.linalg.lstsq(X, params, rcond=None)[0]
    corr = [np.corrcoef(pred[:, j], params[:, j])[0, 1] for j in range(params.shape[1])
            if params[:, j].std() > 1e-9]
    return {"camera_rotation_error_deg": float(np.mean(rot)),
            "camera_translation_error_mm": 1e3 * float(np.mean(trans)),
            "expression_min_correlation": float(np.min(corr)) if corr else float("nan")}


def _contact_sheet(path: Path, records, model, aabb, size, description) -> None:
    from framework.data.contact_sheet import write_contact_sheet

    excluded = sum(r.excluded is not None for r in records)
    write_contact_sheet(path, [r.image for r in records], [r.mask for r in records],
                        [r.landmarks_2d for r in records],
                        [f"{r.id} ({r.split})" for r in records],
                        np.stack([r.camera_to_head for r in records]),
                        np.stack([r.intrinsics for r in records]), (size, size), aabb,
                        head_points=model.identity_shape(),
                        title=f"{description}: {len(records)} frames, {excluded} excluded",
                        excluded=[r.excluded for r in records])
