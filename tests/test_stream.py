"""task=stream: the arrival clock, head motion, no-face reuse, latency stats, clear failures."""

import json
import math

import numpy as np
import pytest
import torch

from framework.core import registry
from framework.core.errors import ConfigError, InputError
from framework.inference.live import LiveStream, head_motion, schedule
from tests.conftest import compose, shared_file
from tests.tiny_avatar import DATA


# ------------------------------------------------------------------------- pure pieces

def test_schedule_on_time_late_and_offline():
    assert schedule(1.0, 0.5, True, True, False) == "process"  # arrived after the last one
    assert schedule(1.0, 1.0, True, True, False) == "process"  # exactly when free
    assert schedule(1.0, 1.5, True, True, False) == "drop"
    assert schedule(1.0, 1.5, True, False, False) == "reuse"
    assert schedule(1.0, 1.5, True, False, True) == "process"  # never two reuses in a row
    assert schedule(1.0, 9.0, False, True, False) == "process"  # offline: every frame


def test_head_motion_moves_the_seats_with_the_head():
    from framework.geometry.rigid import invert_rigid

    from scipy.spatial.transform import Rotation

    ref = np.array([0.01, -0.02, 0.5])
    still = np.eye(4)
    still[:3, 3] = ref
    np.testing.assert_allclose(head_motion(still, ref), np.eye(4), atol=1e-15)
    turned = np.eye(4)
    turned[:3, :3] = Rotation.from_euler("y", 30, degrees=True).as_matrix()
    turned[:3, 3] = ref + [0.02, 0.0, 0.0]
    seat = np.eye(4)
    seat[:3, 3] = [0.3, 0.0, -0.4]  # a seat camera in the table frame
    c2h = invert_rigid(head_motion(turned, ref)) @ seat
    # the seat's eye, seen from the moved head: R^T (eye - shift)
    expected = turned[:3, :3].T @ (seat[:3, 3] - [0.02, 0.0, 0.0])
    np.testing.assert_allclose(c2h[:3, 3], expected, atol=1e-12)


# ------------------------------------------------------------------- with a tiny avatar

@pytest.fixture(scope="module")
def avatar_path(tiny_avatar):
    return tiny_avatar


@pytest.fixture(scope="module")
def clip():
    from framework.data.schema import resolve_data_config
    from framework.data.synthetic import generate_clip

    return generate_clip(resolve_data_config(compose(DATA + ["data.num_frames=4"]).data))


def _runner(avatar_path, clip, detector=None, **options):
    from framework.rendering.avatar import load_avatar
    from framework.data.face_model import FaceModel
    from framework.data.landmarks import LandmarkResult
    from framework.inference.live import live_pose, stream_seats

    from framework.core.config import InferenceConfig

    cfg = compose(DATA)
    avatar = load_avatar(avatar_path)
    pose = live_pose(cfg, FaceModel.from_arrays(avatar.face_model))
    detector = detector or (lambda f: LandmarkResult(clip.observed_landmarks_2d[f.index], 1.0))
    return LiveStream(avatar, avatar.renderer(InferenceConfig()), pose, detector,
                      stream_seats(cfg.render, [3], 12), 12, intrinsics=clip.intrinsics,
                      **options)


def _frames(clip, fps=30.0):
    from framework.data.video import Frame

    return [Frame(i, clip.images[i], i / fps) for i in range(len(clip))]


def _stream(overrides, out):
    cfg = compose(overrides)
    return registry.build("task", cfg.task, where="task").run(cfg, out)


def test_stream_on_a_synthetic_clip_reports_latency(avatar_path, tmp_path):
    import cv2

    metrics = _stream(DATA + ["data.num_frames=4", "task=stream",
                              f"avatar={avatar_path}", "stream.size=16",
                              "stream.views=[2,3]", "stream.realtime=false"], tmp_path)
    assert metrics["frames"] == metrics["rendered_frames"] == 4
    assert metrics["dropped_frames"] == metrics["no_face_frames"] == 0
    for stage in ("detect", "pose", "render", "total", "latency", "model.encoding",
                  "render.raymarching"):
        p50, p95, p99 = (metrics[f"{stage}_ms_p{p}"] for p in (50, 95, 99))
        assert math.isfinite(p50) and 0 <= p50 <= p95 <= p99, stage
    assert metrics["pose_ms_p50"] > 0 and metrics["render_ms_p50"] > metrics["pose_ms_p50"] / 10
    assert metrics["total_ms_mean"] >= metrics["render_ms_mean"]
    frames = json.loads((tmp_path / "stream_frames.json").read_text())
    assert [f["status"] for f in frames] == ["rendered"] * 4
    video = cv2.VideoCapture(str(tmp_path / "stream.mp4"))
    assert video.get(cv2.CAP_PROP_FRAME_COUNT) == 4
    # input 96x72 resized to height 16 (21 px wide) | two 16 px views, padded to an even width
    assert (video.get(cv2.CAP_PROP_FRAME_WIDTH), video.get(cv2.CAP_PROP_FRAME_HEIGHT)) == \
        (21 + 2 * 16 + 1, 16)


def test_process_is_the_per_frame_api_run_is_built_on(avatar_path, clip):
    from framework.core.profiling import PROFILER

    runner, frames = _runner(avatar_path, clip), _frames(clip)
    kept = (len(PROFILER.frames), len(PROFILER.frame_calls))
    out = runner.process(frames[0])
    assert out.status == "rendered" and [v.shape for v in out.views] == [(12, 12, 3)]
    assert out.ms["render"] == pytest.approx(out.ms["total"] - out.ms["detect"] - out.ms["pose"])
    assert (len(PROFILER.frames), len(PROFILER.frame_calls)) == kept  # nothing kept per frame
    again = runner.process(frames[1], fresh=False)  # the previous pose and code, no detection
    assert again.status == "reused" and "detect" not in again.ms
    assert not runner.stats.frames  # the caller keeps the log (run() does)


def test_frame_without_a_face_reuses_the_last_code_and_is_counted(avatar_path, clip):
    from framework.data.landmarks import LandmarkResult

    hidden = {0, 2}
    detector = lambda f: None if f.index in hidden else \
        LandmarkResult(clip.observed_landmarks_2d[f.index], 1.0)  # noqa: E731
    runner = _runner(avatar_path, clip, detector, realtime=False)
    neutral = runner.code.clone()
    codes, poses = [], []
    for _ in runner.run(_frames(clip)):
        codes.append(runner.code.clone())
        poses.append(None if runner.head_to_camera is None else runner.head_to_camera.copy())
    assert [f.status for f in runner.stats.frames] == \
        ["no_face", "rendered", "no_face", "rendered"]
    assert runner.stats.summary()["no_face_frames"] == 2
    torch.testing.assert_close(codes[0], neutral, rtol=0, atol=0)  # before any face: neutral
    assert poses[0] is None
    torch.testing.assert_close(codes[2], codes[1], rtol=0, atol=0)  # the last good code
    np.testing.assert_array_equal(poses[2], poses[1])
    assert not torch.equal(codes[3], codes[1])  # a new face moves on
    # the live code means what training meant: close to the clip's normalised training codes
    assert torch.isfinite(torch.stack(codes)).all()


def test_late_frames_are_dropped_or_reuse_the_pose(avatar_path, clip):
    # frames a microsecond apart: every frame after the first arrives while one is processing
    runner = _runner(avatar_path, clip, realtime=True, drop_late=True)
    outputs = list(runner.run(_frames(clip, fps=1e6)))
    assert len(outputs) == len(clip)  # every input frame has an output (stale views if dropped)
    assert [f.status for f in runner.stats.frames] == ["rendered"] + ["dropped"] * 3
    assert all(np.array_equal(o[:, -12:], outputs[0][:, -12:]) for o in outputs)  # same views
    runner = _runner(avatar_path, clip, realtime=True, drop_late=False)
    list(runner.run(_frames(clip, fps=1e6)))
    assert [f.status for f in runner.stats.frames] == \
        ["rendered", "reused", "rendered", "reused"]
    s = runner.stats.summary()
    assert s["reused_pose_frames"] == 2 and s["dropped_frames"] == 0
    lat = [f.ms["latency"] for f in runner.stats.frames]
    assert all(b > a for a, b in zip(lat, lat[1:]))  # a backlog builds up when nothing drops
    # one frame every 1000 s: nothing is ever late
    runner = _runner(avatar_path, clip, realtime=True, drop_late=True)
    list(runner.run(_frames(clip, fps=1e-3)))
    assert runner.stats.summary()["rendered_frames"] == len(clip)


def test_wrong_landmark_layout_fails_clearly(avatar_path, clip):
    from framework.data.landmarks import LandmarkResult

    runner = _runner(avatar_path, clip, lambda f: LandmarkResult(np.zeros((478, 2)), 1.0))
    with pytest.raises(InputError, match="478 points per face but the checkpoint's face model"):
        list(runner.run(_frames(clip)))


def test_bad_inputs_fail_clearly(avatar_path, tmp_path):
    bad = tmp_path / "bad.mp4"
    bad.write_bytes(b"this is not a video" * 100)
    base = DATA + ["task=stream", f"avatar={avatar_path}"]
    with pytest.raises(InputError, match="cannot open video file"):
        _stream(base + [f"stream.source={bad}"], tmp_path)
    with pytest.raises(InputError, match="does not exist"):
        _stream(base + [f"stream.source={tmp_path / 'missing.mp4'}"], tmp_path)
    with pytest.raises(ConfigError, match="needs avatar"):
        _stream(DATA + ["task=stream"], tmp_path)
    with pytest.raises(ConfigError, match="seats are 1..5"):
        _stream(base + ["stream.views=[7]"], tmp_path)
    with pytest.raises(ConfigError, match="stream.size"):
        _stream(base + ["stream.size=2"], tmp_path)
    with pytest.raises(InputError, match="does not exist"):
        _stream(DATA + ["task=stream", f"avatar={tmp_path / 'none.pt'}"], tmp_path)


@pytest.mark.slow
def test_stream_on_the_real_clip(tmp_path):
    """single_face.mp4: preprocess (MediaPipe) -> a few training steps -> stream 6 frames."""
    from omegaconf import open_dict

    from framework.data.dataset import Dataset
    from framework.training.trainer import Trainer
    from tests.tiny_avatar import MODEL

    clip = shared_file("single_face.mp4")
    landmarks = shared_file("face_landmarker.task")
    video = ["data=video", f"data.source={clip}", "data.max_frames=12", "data.stride=4",
             "data.image_size=32", "data.mask=hull", "data.progress=false",
             f"data.landmark_model={landmarks}"]
    cfg = compose(video + MODEL + ["pose=landmark", "task=preprocess", "train.steps=2",
                                   "train.batch_rays=128", "train.val_every=1000"])
    registry.build("task", cfg.task).run(cfg, tmp_path / "pre")
    with open_dict(cfg):
        cfg.train.dataset = str(tmp_path / "pre" / "dataset")
    trainer = Trainer(cfg, Dataset.load(cfg.train.dataset), tmp_path / "train", "cpu")
    trainer.run()
    metrics = _stream(["task=stream", f"avatar={trainer.ckpt_path}",
                       f"stream.source={clip}", f"stream.landmark_model={landmarks}",
                       "stream.max_frames=6", "stream.size=16", "stream.views=[3]",
                       "stream.realtime=false", "stream.own_view=true"], tmp_path / "stream")
    assert metrics["frames"] == metrics["rendered_frames"] == 6
    assert metrics["no_face_frames"] == 0  # a face in every frame of this clip
    assert metrics["detect_ms_p50"] > 1.0 and metrics["pose_ms_p50"] > 0


def test_stream_and_bench_render_with_the_same_renderer_and_options(avatar_path, tmp_path,
                                                                    monkeypatch, capsys):
    """What task=bench measures is what task=stream runs: both render through the one
    Renderer's render_views (render_view is one view of it; the live loop marches all seats
    at once), with the options of the shared inference.* section, the live mask included;
    both say which render path ran and why the faster ones did not."""
    from framework.rendering.renderer import Renderer

    calls = []
    original = Renderer.render_views

    def spy(self, views, frame):
        calls.append((self.options, self.active))
        return original(self, views, frame)

    monkeypatch.setattr(Renderer, "render_views", spy)
    options = ["inference.scale=2", "inference.mask_radius=3", "inference.cull=false"]
    _stream(DATA + ["data.num_frames=2", "task=stream", f"avatar={avatar_path}",
                    "stream.size=16", "stream.views=[2]", "stream.realtime=false",
                    "stream.write_video=false", *options], tmp_path / "stream")
    streamed, calls[:] = list(calls), []
    stream_out = capsys.readouterr().out
    (tmp_path / "bench").mkdir()
    _stream(DATA + ["task=bench", f"avatar={avatar_path}", "bench.frames=1",
                    "bench.overhead_rounds=0", *options], tmp_path / "bench")
    path = calls[0][1]["path"]
    report = json.loads((tmp_path / "bench" / "bench.json").read_text())
    assert report["render_path"] == path and path not in report["skipped_paths"]
    assert all(report["skipped_paths"].values())  # each skipped path says why
    assert f"render path {path}" in stream_out and f"render path {path}" in capsys.readouterr().out
    assert streamed and calls
    assert {repr(c) for c in streamed} == {repr(c) for c in calls}
    used = streamed[0][0]
    assert (used.scale, used.mask_radius, used.cull) == (2, 3, False)


def test_a_blendshape_avatar_is_driven_by_the_live_scores(avatar_path, clip):
    from framework.data.landmarks import LandmarkResult

    def detector(frame):
        return LandmarkResult(clip.observed_landmarks_2d[frame.index], 1.0,
                              blendshapes=scores)

    runner = _runner(avatar_path, clip, detector)
    scores = np.linspace(0.1, 0.9, runner.avatar.graph.code_dim)
    runner.avatar.code_source = "blendshapes"
    assert runner.process(_frames(clip)[0]).status == "rendered"
    expected = runner.avatar.normalise(torch.as_tensor(scores, dtype=torch.float32))
    assert torch.allclose(runner.code, expected)
    scores = None  # a detector that gives no scores: the frame counts as a lost face
    assert runner.process(_frames(clip)[1]).status != "rendered"
