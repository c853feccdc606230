"""Capture-path latency on the real clip, side by side: landmark stages and pose estimators.

    python bench/capture.py [--clip ../shared/data/single_face.mp4] [--out bench/results]

Per frame (median and p90 over the clip, ms): LiteRT FaceLandmarker with tracking (detector
skipped) and without (detector every frame), the blendshape model alone, selfie segmentation,
and the pose estimators on the detected landmarks: ``landmark`` (live) and ``threedmm``'s
single-frame refinement. Prints a table, writes JSON.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"


def _times(fn, items):
    out = []
    for x in items:
        t0 = time.perf_counter()
        fn(x)
        out.append(1e3 * (time.perf_counter() - t0))
    return np.array(out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clip", default=str(DATA / "single_face.mp4"))
    parser.add_argument("--out", default=str(ROOT / "bench" / "results"))
    args = parser.parse_args()

    from framework.core import registry
    from framework.data.landmarks import LandmarkTrack
    from framework.data.landmarks.mediapipe import MediaPipeLandmarks
    from framework.data.masks import SelfieSegmenter
    from framework.data.video import read_frames
    from framework.core.discovery import load_plugins
    from framework.core.io import write_json
    from plugins.pose.landmark import camera_matrix

    load_plugins()
    frames = [f.image for f in read_frames(args.clip)]
    bundle = DATA / "face_landmarker.task"
    tracked = MediaPipeLandmarks(bundle, tracking=True)
    results = [tracked.detect(frames[0])]
    rows = {"landmarker, tracking (ROI from last frame)": _times(
        lambda im: results.append(tracked.detect(im)), frames[1:])}
    fresh = MediaPipeLandmarks(bundle, tracking=False)
    rows["landmarker, detector every frame"] = _times(fresh.detect, frames)
    rows["  of which: blendshapes"] = _times(lambda r: tracked.blendshape_scores(r.points_2d),
                                             results)
    seg = SelfieSegmenter(DATA / "selfie_segmentation.tflite")
    rows["selfie segmentation"] = _times(seg, frames)

    h, w = frames[0].shape[:2]
    track = LandmarkTrack.collect(list(enumerate(results)), (h, w), tracked.layout)
    threedmm = registry.build("pose", "threedmm")
    fit = threedmm.fit(track)
    K = camera_matrix(threedmm.cfg, (h, w))
    live = registry.build("pose", "landmark", face_model=fit.face_model)
    rows["pose=landmark (SQPnP + linear code)"] = _times(lambda p: live.estimate(p, K),
                                                         track.points_2d)
    rows["pose=threedmm, one frame (L-BFGS)"] = _times(lambda p: threedmm.estimate(p, K),
                                                       track.points_2d[::6])
    t0 = time.perf_counter()
    registry.build("pose", "threedmm").fit(track)
    clip_ms = 1e3 * (time.perf_counter() - t0) / len(track.frame_ids)

    print(f"clip: {args.clip} ({len(frames)} frames, {w}x{h}); face model C="
          f"{fit.face_model.expression_dim}")
    print(f"{'stage':48s} {'median ms':>10s} {'p90 ms':>8s}")
    report = {}
    for name, t in rows.items():
        print(f"{name:48s} {np.median(t):10.2f} {np.percentile(t, 90):8.2f}")
        report[name] = {"median_ms": float(np.median(t)), "p90_ms": float(np.percentile(t, 90)),
                        "n": int(len(t))}
    print(f"{'pose=threedmm clip fit, per frame':48s} {clip_ms:10.2f} {'':>8s}")
    report["pose=threedmm clip fit, per frame"] = {"mean_ms": clip_ms}
    out = Path(args.out)
    write_json(out / "capture.json", {"clip": args.clip, "frames": len(frames),
                                      "size": [h, w], "stages": report})
    print(f"wrote {out / 'capture.json'}")


if __name__ == "__main__":
    main()
