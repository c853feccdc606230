"""The synthetic head through the real capture path: are the estimated cameras right?

Renders the synthetic talking head (turning, talking, known cameras) to an MP4, runs it
through ``task=preprocess data=video`` exactly as a user's clip (MediaPipe landmarks, the
clip-built face model, the pose fit, the SVD correction, crops), and compares each frame's
estimated camera with the truth (``framework/geometry/camera_agreement.py``): the relative
rotation between frames (what the field needs), and after a similarity alignment the absolute
rotation, translation and the head frame's scale (the face model's metric depth scale).

Rows: the field of view the pose fit assumes (``pose.fov_deg``) -- the webcam's true one and
the default -- so a wrong intrinsic assumption shows as its own row.

    python bench/capture_cameras.py --frames 60 --out bench/results/capture_cameras
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def synthetic_video(path: Path, frames: int, yaw: float, seed: int = 0):
    """Write the synthetic clip to ``path``; returns its config and true head-to-camera."""
    from framework.data.synthetic import SyntheticConfig, generate_clip
    from framework.data.video_writer import write_mp4

    cfg = SyntheticConfig(num_frames=frames, yaw_range=yaw, seed=seed)
    clip = generate_clip(cfg)
    write_mp4(path, clip.images, cfg.fps)
    return cfg, np.asarray(clip.head_to_camera)


def capture(video: Path, out: Path, fov: float):
    """``task=preprocess data=video`` on ``video`` (the user's path); the dataset's frame ids
    and estimated head-to-camera transforms."""
    from framework.data.dataset import Dataset
    from framework.geometry.rigid import invert_rigid
    from tests.conftest import run_cli

    proc = run_cli("task=preprocess", "data=video", f"data.source={video}",
                   f"data.dataset_dir={out / 'dataset'}", f"hydra.run.dir={out}",
                   f"pose.fov_deg={fov}", "data.progress=false", cwd=REPO, timeout=900)
    if proc.returncode != 0:
        raise SystemExit(f"preprocess failed:\n{proc.stderr[-2000:]}")
    dataset = Dataset.load(out / "dataset")
    return dataset.ids(), np.asarray(invert_rigid(dataset.cameras()))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--yaw", type=float, default=40.0)
    parser.add_argument("--out", type=Path, default=REPO / "bench/results/capture_cameras")
    args = parser.parse_args()

    from framework.geometry.camera_agreement import camera_agreement

    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        video = Path(tmp) / "synthetic.mp4"
        cfg, truth = synthetic_video(video, args.frames, args.yaw)
        for fov in (cfg.fov, 60.0):
            ids, estimated = capture(video, Path(tmp) / f"fov{fov:g}", fov)
            row = {"pose.fov_deg": fov, "webcam_fov_deg": cfg.fov, "frames": len(ids),
                   **camera_agreement(estimated, truth[ids])}
            rows.append(row)
    keys = list(rows[0])
    print(" | ".join(keys))
    for row in rows:
        print(" | ".join(f"{row[k]:.3f}" if isinstance(row[k], float) else str(row[k])
                         for k in keys))
    (args.out / "capture_cameras.json").write_text(json.dumps(rows, indent=2))
    _plot(rows, args.out / "capture_cameras.png")


def _plot(rows, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = ["relative_rotation_error_deg_mean", "rotation_error_deg_mean",
             "translation_error_mm_mean", "head_frame_scale"]
    fig, axes = plt.subplots(1, len(names), figsize=(4 * len(names), 3))
    for ax, name in zip(axes, names):
        ax.bar([f"fov {r['pose.fov_deg']:g}" for r in rows], [r[name] for r in rows])
        ax.set_title(name, fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)


if __name__ == "__main__":
    main()
