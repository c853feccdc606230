"""The live path: frame -> landmarks -> ``landmark`` pose -> code -> seat views, on a clock.

Each frame *arrives* at its timestamp (the source's fps; a camera's frames at the wall-clock time
they were read). Processing one frame (detect + pose + render) takes what it measures, on a
virtual clock that starts when the pipeline is free, so a file is streamed "as if live" without
sleeping. A frame that arrives while the previous one is still being processed is *late*:
``drop_late`` drops it (the output shows the last views again), otherwise it is rendered with the
previous pose and code, skipping detection and pose (never two in a row, so the pose keeps
updating). A frame without a face (or whose pose fit fails) reuses the last good pose and code --
the neutral code and the rest pose before the first face. Every case is counted.

The seats of the round table live in the *table* frame: the subject's head at rest, facing the
webcam (OpenCV axes, docs/capture.md). With ``head_motion`` the head moves in it as it moves
relative to the webcam (rotation, and translation since the first face), so the others see the
subject turn; the own view re-renders the webcam's own camera (self-reenactment).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, Iterable, Iterator, List, Optional

import numpy as np
import torch

from framework.core.errors import ConfigError, InputError
from framework.core.profiling import PROFILER
from framework.geometry.cameras import resize_intrinsics
from framework.geometry.rigid import invert_rigid
from framework.rendering.culling import dilated_mask
from framework.rendering.renderer import ViewRequest

#: stages reported per frame (ms), besides the render categories of framework/core/profiling.py
STAGES = ("detect", "pose", "render", "total", "latency")
PERCENTILES = (50, 95, 99)


def schedule(arrival: float, free_at: float, realtime: bool, drop_late: bool,
             previous_reused: bool) -> str:
    """What to do with a frame arriving at ``arrival`` (s) when the pipeline is free at
    ``free_at``: ``process`` (on time, or not real time), ``drop``, or ``reuse`` (render with
    the previous pose and code; not twice in a row)."""
    if not realtime or arrival >= free_at:
        return "process"
    if drop_late:
        return "drop"
    return "process" if previous_reused else "reuse"


def head_motion(head_to_camera: np.ndarray, reference_translation: np.ndarray) -> np.ndarray:
    """The head's pose in the table frame ``[4, 4]``: its rotation relative to facing the webcam
    and its translation since ``reference_translation`` (the first face)."""
    motion = np.array(head_to_camera, dtype=np.float64)
    motion[:3, 3] -= reference_translation
    return motion


@dataclass
class FrameOutcome:
    """What happened to one input frame (the per-frame log, ``stream_frames.json``)."""

    index: int
    arrival_ms: float
    status: str  # rendered | dropped | reused | no_face
    ms: Dict[str, float] = field(default_factory=dict)


@dataclass
class LiveFrame:
    """One processed frame: its status (rendered | reused | no_face), the views (own view
    first when asked, then the seats) and ms per stage and render category."""

    status: str
    views: List[np.ndarray]
    ms: Dict[str, float]


@dataclass
class LiveStats:
    frames: List[FrameOutcome] = field(default_factory=list)
    #: the renderer's render path and why faster ones were skipped (``Renderer.path_report``)
    render_path: str = ""

    def count(self, status: str) -> int:
        return sum(f.status == status for f in self.frames)

    def summary(self) -> Dict[str, float]:
        """Counts, and p50/p95/p99/mean ms per stage and render category over processed frames
        (detect and pose over the frames that ran them)."""
        out: Dict[str, float] = {
            "frames": len(self.frames),
            "rendered_frames": sum(f.status != "dropped" for f in self.frames),
            "dropped_frames": self.count("dropped"), "reused_pose_frames": self.count("reused"),
            "no_face_frames": self.count("no_face")}
        keys = sorted({k for f in self.frames for k in f.ms})
        for key in keys:
            values = np.array([f.ms[key] for f in self.frames if key in f.ms])
            for p in PERCENTILES:
                out[f"{key}_ms_p{p}"] = float(np.percentile(values, p))
            out[f"{key}_ms_mean"] = float(values.mean())
        if self.frames:
            span = (self.frames[-1].arrival_ms - self.frames[0].arrival_ms) / 1000.0
            out["input_fps"] = (len(self.frames) - 1) / span if span > 0 else 0.0
        return out

    def table(self) -> str:
        """The printed latency table: one row per stage / render category."""
        s = self.summary()
        keys = [k for k in STAGES if f"{k}_ms_p50" in s] + sorted(
            {k.rsplit("_ms_", 1)[0] for k in s if "_ms_" in k} - set(STAGES))
        lines = [f"{'stage':<22}{'p50':>9}{'p95':>9}{'p99':>9}{'mean':>9}  ms",
                 "-" * 61]
        for k in keys:
            lines.append(f"{k:<22}" + "".join(f"{s[f'{k}_ms_{q}']:9.1f}"
                                              for q in ("p50", "p95", "p99", "mean")))
        lines.append(f"frames {s['frames']}: rendered {s['rendered_frames']}, dropped "
                     f"{s['dropped_frames']}, reused pose {s['reused_pose_frames']}, no face "
                     f"{s['no_face_frames']}")
        if self.render_path:
            lines.append(self.render_path)
        return "\n".join(lines)


#: ``detector(frame) -> LandmarkResult | None`` (None: no face in the frame)
Detector = Callable[[object], Optional[object]]


class LiveStream:
    """Runs the live path over ``frames`` (``framework.data.video.Frame``), yielding one output
    image ``[H, W, 3]`` uint8 per input frame: input | own view | seat views.

    ``renderer`` is the avatar's one view renderer (framework/rendering/renderer.py, options from
    ``inference.*``); with ``inference.mask_radius > 0`` each seat view casts rays only near the
    previous frame's opacity of that seat. ``seats`` are ``(K, camera_to_table)`` of the views,
    all ``size`` x ``size``; ``intrinsics`` is the source camera's ``K`` (None: the pose
    estimator's from its fov and the image size).
    """

    def __init__(self, avatar, renderer, pose, detector: Detector, seats, size: int,
                 intrinsics: Optional[np.ndarray] = None, own_view: bool = False,
                 follow_head: bool = True, realtime: bool = True, drop_late: bool = True,
                 live_camera: bool = False):
        self.avatar, self.renderer, self.pose, self.detector = avatar, renderer, pose, detector
        self.seats, self.size, self.K = seats, size, intrinsics
        self.own_view, self.follow_head = own_view, follow_head
        self.realtime, self.drop_late, self.live_camera = realtime, drop_late, live_camera
        self.stats = LiveStats(render_path=renderer.path_report())
        self._masks: List[Optional[torch.Tensor]] = [None] * len(seats)
        self.code = avatar.normalise(torch.zeros(avatar.graph.code_dim))  # neutral, until a face
        self.head_to_camera: Optional[np.ndarray] = None
        self._reference: Optional[np.ndarray] = None  # translation of the first face
        self._webcam_K: Optional[np.ndarray] = None
        self._views: List[np.ndarray] = []

    # -- one frame
    def estimate(self, frame):
        """(head_to_camera, normalised code, K) of the frame, or None (no face / failed fit):
        the live path without the render, what a browser-path sender sends."""
        with PROFILER.section("detect"):
            found = self.detector(frame)
        with PROFILER.section("pose"):
            if found is None:
                return None
            points = np.asarray(found.points_2d)
            model = self.pose.face_model
            if points.shape != (model.num_landmarks, 2):
                raise InputError(f"stream: the landmark source gives {points.shape[0]} points "
                                 f"per face but the checkpoint's face model has "
                                 f"{model.num_landmarks}: it was trained on another kind of "
                                 "clip (synthetic vs real video)")
            try:
                obs = self.pose.estimate(points, self.K, image_size=frame.image.shape[:2],
                                         confidence=float(found.confidence))
            except InputError:  # PnP found no pose: a lost face, not a broken stream
                return None
            scores = found.blendshapes if self.avatar.code_source == "blendshapes" \
                else obs.expression
            if scores is None:
                return None
            code = torch.as_tensor(np.asarray(scores), dtype=torch.float32)
            if not (torch.isfinite(code).all() and np.isfinite(obs.head_to_camera).all()):
                return None
            return obs.head_to_camera, self.avatar.normalise(code), obs.intrinsics

    def _camera(self, K, camera_to_table, height, width):
        device = self.avatar.device
        c2h = camera_to_table
        if self.follow_head and self.head_to_camera is not None:
            c2h = invert_rigid(head_motion(self.head_to_camera, self._reference)) @ c2h
        return (torch.as_tensor(K, dtype=torch.float32, device=device),
                torch.as_tensor(c2h, dtype=torch.float32, device=device), height, width)

    def _render(self, image_shape) -> List[np.ndarray]:
        renderer, radius = self.renderer, self.renderer.options.mask_radius
        frame = renderer.prepare(self.code)
        views = []
        if self.own_view:
            views.append(self._own_view(image_shape, frame))
        seats = [ViewRequest(*self._camera(K, c2t, self.size, self.size), self._masks[s])
                 for s, (K, c2t) in enumerate(self.seats)]
        for s, out in enumerate(renderer.render_views(seats, frame)):  # one march, all seats
            if radius:
                self._masks[s] = dilated_mask(out["opacity"], radius)
            views.append(to_u8(out["rgb"]))
        return views

    def _own_view(self, image_shape, frame) -> np.ndarray:
        """The subject's webcam re-rendered at the panel height (background before a face)."""
        h, w = image_shape[:2]
        height, width = self.size, max(1, round(w * self.size / h))
        if self.head_to_camera is None:
            return np.broadcast_to(to_u8(self.avatar.background), (height, width, 3)).copy()
        K = resize_intrinsics(self._webcam_K, width / w, height / h)
        device = self.avatar.device
        out = self.renderer.render_view(
            torch.as_tensor(K, dtype=torch.float32, device=device),
            torch.as_tensor(invert_rigid(self.head_to_camera), dtype=torch.float32,
                            device=device), height, width, frame)
        return to_u8(out["rgb"])

    def process(self, frame, fresh: bool = True) -> LiveFrame:
        """Detect -> pose -> render one frame now (``fresh=False``: with the previous pose and
        code). The per-frame API for callers with their own clock (``task=serve``); ``run``
        is built on it."""
        status = "reused"
        enabled, PROFILER.enabled = PROFILER.enabled, True
        try:
            with PROFILER.frame():
                if fresh:
                    found = self.estimate(frame)
                    status = "rendered" if found is not None else "no_face"
                    if found is not None:
                        self.head_to_camera, self.code, self._webcam_K = found
                        if self._reference is None:
                            self._reference = self.head_to_camera[:3, 3].copy()
                self._views = self._render(frame.image.shape)
        finally:
            PROFILER.enabled = enabled
        ms = PROFILER.frames.pop()  # popped, so a long-running stream keeps nothing per frame
        PROFILER.frame_calls.pop()
        ms["render"] = ms["total"] - ms.get("detect", 0.0) - ms.get("pose", 0.0)
        return LiveFrame(status, self._views, ms)

    # -- the loop
    def run(self, frames: Iterable) -> Iterator[np.ndarray]:
        """Process ``frames`` in order; yields the output image of every input frame."""
        first_time, wall0, free_at, previous_reused = None, time.perf_counter(), 0.0, False
        for frame in frames:
            if first_time is None:
                self.warm_up(frame)
                first_time, wall0 = frame.time_s, time.perf_counter()
            arrival = (time.perf_counter() - wall0) if self.live_camera \
                else frame.time_s - first_time
            action = schedule(arrival, free_at, self.realtime, self.drop_late,
                              previous_reused)
            record = FrameOutcome(frame.index, 1000.0 * arrival, "dropped")
            if action != "drop":
                start = max(arrival, free_at)
                result = self.process(frame, fresh=action == "process")
                free_at = start + result.ms["total"] / 1000.0
                record.status = result.status
                record.ms = {**result.ms, "latency": 1000.0 * (free_at - arrival)}
                previous_reused = action == "reuse"
            self.stats.frames.append(record)
            yield self.compose(frame.image, record.status)

    def warm_up(self, frame) -> None:
        """Process a first frame once off the clock: first calls pay for lazy imports and
        allocations, which are start-up cost, not per-frame latency. State is reset after."""
        code = self.code
        self.process(frame, fresh=True)
        self.code, self.head_to_camera, self._reference, self._webcam_K = code, None, None, None
        self._masks = [None] * len(self.seats)

    def compose(self, image: np.ndarray, status: str) -> np.ndarray:
        """Input (resized to the view height, with its status) | views, side by side, padded
        to even sides (what video codecs need)."""
        import cv2

        h, w = image.shape[:2]
        panel = cv2.resize(image, (max(1, round(w * self.size / h)), self.size),
                           interpolation=cv2.INTER_AREA)
        if status != "rendered":
            cv2.putText(panel, status.replace("_", " "), (2, self.size - 4),
                        cv2.FONT_HERSHEY_SIMPLEX, max(self.size / 320, 0.25), (255, 64, 64), 1,
                        cv2.LINE_AA)
        return pad_even(np.concatenate([panel, *self._views], axis=1))  # the first frame renders


def pad_even(image: np.ndarray) -> np.ndarray:
    """Pad ``[H, W, 3]`` to even sides with black (what 4:2:0 video codecs need)."""
    return np.pad(image, ((0, image.shape[0] % 2), (0, image.shape[1] % 2), (0, 0)))


def to_u8(image: torch.Tensor) -> np.ndarray:
    return (image.clamp(0, 1).cpu().numpy() * 255 + 0.5).astype(np.uint8)


# ------------------------------------------------------------------ from stream.* to a stream

def open_source(cfg, opts, code_source: str = "fit"):
    """(frames, detector, intrinsics | None, is a live camera, fps) for ``stream.source``; the
    detector computes MediaPipe's blendshape scores when the avatar is driven by them."""
    from framework.data.landmarks import LandmarkResult
    from framework.data.video import VideoSource

    if opts.source is None:
        from framework.data.schema import resolve_data_config
        from framework.data.synthetic import generate_clip
        from framework.data.video import Frame

        data = resolve_data_config(cfg.data) if cfg.get("data") is not None else None
        if data is None or data.name != "synthetic":
            raise ConfigError("stream.source is null, which streams the synthetic clip: set "
                              "data=synthetic, or give stream.source=<video | folder | camera>")
        clip = generate_clip(data)
        picked = list(range(0, len(clip), opts.stride))[:opts.max_frames]
        frames = [Frame(i, clip.images[i], i / data.fps) for i in picked]

        def detector(frame):
            return LandmarkResult(clip.observed_landmarks_2d[frame.index], 1.0)

        if code_source != "fit":
            raise ConfigError(f"stream: this avatar is driven by {code_source}, which the "
                              "synthetic clip does not give: set stream.source=<video>")
        return frames, detector, clip.intrinsics, False, data.fps
    video = VideoSource(opts.source, stride=opts.stride, max_frames=opts.max_frames)
    return video, landmark_detector(opts, code_source), None, video.kind == "camera", \
        video.fps / opts.stride


def landmark_detector(opts, code_source: str = "fit"):
    """MediaPipe's detector of ``stream.*`` for one thread (its LiteRT interpreter is not
    shared: the host's code sender, serve.me, has its own beside the render thread's)."""
    from framework.data.landmarks.mediapipe import MediaPipeLandmarks

    landmarker = MediaPipeLandmarks(opts.landmark_model, opts.min_detection_confidence,
                                    opts.min_presence_confidence,
                                    blendshapes=code_source == "blendshapes")
    return lambda frame: landmarker.detect(frame.image)


_LIVE_POSE_FIELDS = ("fov_deg", "intrinsics", "expression_ridge")


def _live_pose_config(cfg) -> Dict[str, Any]:
    """The live pose estimator ``stream.pose``'s config with the camera fields
    (:data:`_LIVE_POSE_FIELDS`) of the ``pose`` section, whichever estimator it names
    (training typically used another)."""
    pose = cfg.get("pose")
    return {"name": cfg.stream.pose, **{k: pose[k] for k in _LIVE_POSE_FIELDS
                                        if pose is not None and k in pose}}


def live_pose(cfg, face_model):
    """The live estimator with the checkpoint's face model (:func:`_live_pose_config`)."""
    from framework.core import registry

    return registry.build("pose", _live_pose_config(cfg), where="stream.pose",
                          face_model=face_model)


def live_pose_fields(cfg) -> Dict[str, Any]:
    """The live estimator's resolved camera fields (defaults filled in), as plain values: what
    a page joining with its camera uses (framework/inference/web/page/sender.js)."""
    from framework.core import registry

    resolved = registry.resolve_config("pose", _live_pose_config(cfg), where="stream.pose")
    fields = {k: getattr(resolved, k) for k in _LIVE_POSE_FIELDS}
    fields["intrinsics"] = None if fields["intrinsics"] is None else \
        [float(v) for v in fields["intrinsics"]]
    return fields


def stream_seats(render_opts, views, size):
    """``(K, camera_to_head)`` of the seats ``stream.views`` chooses (empty: all others) of
    ``render.*``'s table."""
    from framework.geometry.cameras import table_seats

    seats = table_seats(render_opts, size)
    bad = [v for v in views if not 1 <= v <= len(seats)]
    if bad:
        raise ConfigError(f"stream.views={list(views)}: seats are 1..{len(seats)} "
                          f"(render.seats={render_opts.seats})")
    return [seats[v - 1] for v in views] if views else seats


def live_runner(avatar, renderer, cfg, opts, detector, intrinsics, live_camera):
    """The ``LiveStream`` of ``stream.*`` for ``avatar`` and its renderer, posed with the
    checkpoint's face model (task=stream and task=serve)."""
    from framework.data.face_model import FaceModel
    from framework.inference.live import LiveStream

    if not avatar.face_model:
        raise ConfigError(f"checkpoint {avatar.path} carries no face model; the live pose "
                          "needs one (train on a dataset written by task=preprocess)")
    face_model = FaceModel.from_arrays(avatar.face_model, where=f"{avatar.path} face model")
    return LiveStream(avatar, renderer, live_pose(cfg, face_model), detector,
                      stream_seats(cfg.render, opts.views, opts.size), opts.size,
                      intrinsics=intrinsics, own_view=opts.own_view,
                      follow_head=opts.head_motion, realtime=opts.realtime,
                      drop_late=opts.drop_late, live_camera=live_camera)


def write_frame_log(stats, path: Path) -> None:
    """``stream_frames.json``: per input frame its index, arrival ms, status and ms per stage."""
    from framework.core.io import write_json

    write_json(path, [{"index": f.index, "arrival_ms": f.arrival_ms, "status": f.status,
                       "ms": f.ms} for f in stats.frames])
