"""``task=stream``: the live path on a video file, an image folder, a camera or a synthetic clip.

Per frame: landmarks (MediaPipe on LiteRT; the synthetic landmark source for a synthetic clip)
-> ``pose=landmark`` with the checkpoint's face model -> raw code -> normalised code and head
pose -> the round table's seat views (framework/inference/live.py). Writes ``stream.mp4`` (input | views),
``stream_frames.json`` (per-frame status and stage ms) and the latency percentiles (metrics.json),
and prints the latency table.
"""

from __future__ import annotations

from pathlib import Path
from typing import Dict

from framework.core.contracts import Task
from framework.core.errors import ConfigError
from framework.core.registry import register


@register("task", "stream")
class StreamTask(Task):
    """Stream a clip or camera through landmarks -> pose -> code -> seat views, as if live."""

    def run(self, cfg, output_dir) -> Dict[str, float]:
        from omegaconf import OmegaConf

        from framework.inference.avatar import checkpoint_of, load_for_inference

        opts = OmegaConf.to_object(cfg.stream)
        checkpoint = checkpoint_of(cfg, "stream")
        avatar, renderer = load_for_inference(checkpoint, cfg)
        frames, detector, intrinsics, live, fps = open_source(cfg, opts, avatar.code_source)
        return stream(avatar, renderer, cfg, opts, frames, detector, intrinsics, live, fps,
                      Path(output_dir))


def open_source(cfg, opts, code_source: str = "fit"):
    """(frames, detector, intrinsics | None, is a live camera, fps) for ``stream.source``; the
    detector computes MediaPipe's blendshape scores when the avatar is driven by them."""
    from framework.data.landmarks import LandmarkResult
    from framework.data.video import VideoSource

    if opts.source is None:
        from framework.data.config import resolve_data_config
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
    from framework.data.landmarks.mediapipe import MediaPipeLandmarks

    landmarker = MediaPipeLandmarks(opts.landmark_model, opts.min_detection_confidence,
                                    opts.min_presence_confidence,
                                    blendshapes=code_source == "blendshapes")
    return video, lambda frame: landmarker.detect(frame.image), None, \
        video.kind == "camera", video.fps / opts.stride


def live_pose(cfg, face_model):
    """``pose=landmark`` with the checkpoint's face model; the camera fields (``fov_deg``,
    ``intrinsics``, ``expression_ridge``) are read from the ``pose`` section whichever
    estimator it names (training typically used ``threedmm``)."""
    from framework.core import registry

    pose = cfg.get("pose")
    fields = {k: pose[k] for k in ("fov_deg", "intrinsics", "expression_ridge")
              if pose is not None and k in pose}
    return registry.build("pose", {"name": "landmark", **fields}, where="pose",
                          face_model=face_model)


def seat_cameras(render_opts, views, size):
    """``(K, camera_to_table)`` of the chosen seats (``stream.views``; empty: all others)."""
    from framework.geometry.cameras import round_table_seats

    seats = round_table_seats(render_opts.seats, render_opts.table_radius,
                              render_opts.seat_height, fov=render_opts.fov,
                              image_size=(size, size))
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
                      seat_cameras(cfg.render, opts.views, opts.size), opts.size,
                      intrinsics=intrinsics, own_view=opts.own_view,
                      follow_head=opts.head_motion, realtime=opts.realtime,
                      drop_late=opts.drop_late, live_camera=live_camera)


def write_frame_log(stats, path: Path) -> None:
    """``stream_frames.json``: per input frame its index, arrival ms, status and ms per stage."""
    from framework.core.io import write_json

    write_json(path, [{"index": f.index, "arrival_ms": f.arrival_ms, "status": f.status,
                       "ms": f.ms} for f in stats.frames])


def stream(avatar, renderer, cfg, opts, frames, detector, intrinsics, live_camera, fps,
           output_dir):
    from framework.data.video_writer import write_mp4

    runner = live_runner(avatar, renderer, cfg, opts, detector, intrinsics, live_camera)
    print(f"stream: renderer {renderer.active}")
    outputs = _shown(runner.run(frames), opts.window)
    if opts.write_video:
        write_mp4(output_dir / "stream.mp4", outputs, fps)
    else:
        for _ in outputs:
            pass
    stats = runner.stats
    write_frame_log(stats, output_dir / "stream_frames.json")
    print(stats.table())
    if opts.write_video:
        print(f"stream: {output_dir / 'stream.mp4'}")
    return stats.summary()


def _shown(images, window: bool):
    """Pass the output images through, showing them in a window when asked and possible."""
    if not window:
        yield from images
        return
    import os
    import sys

    import cv2

    name = "roundtable stream"
    try:
        if sys.platform.startswith("linux") and not os.environ.get("DISPLAY"):
            raise cv2.error("no DISPLAY")
        cv2.namedWindow(name)
    except cv2.error as err:
        print(f"stream: no window ({str(err).splitlines()[0]}); writing the video only")
        yield from images
        return
    try:
        for image in images:
            cv2.imshow(name, image[..., ::-1])
            cv2.waitKey(1)
            yield image
    finally:
        cv2.destroyWindow(name)
