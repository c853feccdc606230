"""Avatar quality, one row per (clip, configuration), through the main job a user runs.

Each row is ``python -m framework.run <row's overrides>`` (preprocess -> train -> evaluate ->
render) in its own run directory, one after another in this process's machine (never two at
once: a time-budgeted training run measures the machine too). Printed as a table, written as
``quality.json`` and ``quality.png`` (each row's held-out side-by-side and its seat views).

Rows with ``perturb`` train on the dataset with every *train* camera perturbed by a random
rotation and translation of the given size (held-out cameras stay exact, so scoring is fair),
and report the cameras' error against the truth before and after refinement.

``--fields nerf,gaussians`` runs every row once per field (``field=<name>``), interleaved
row by row, so the two representations meet the same moments of the machine; ``--seeds 0,1,2``
repeats each. Each row also says where its error is: PSNR inside the face, on the hair (the
rest of the mask), on the mask's border and on the background (``psnr_face_val`` ...; the
error image beside the regions is ``<row>/evaluate/error_regions.png``).

    python bench/quality.py --rows synthetic,synthetic_pose --preset fast
    python bench/quality.py --rows synthetic,carphone,single_face --fields nerf,gaussians
    python bench/quality.py --list
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
SHARED = REPO.parent / "shared" / "data"

#: row name -> (clip, overrides, perturb (deg, mm)); the clip is "synthetic" (data=synthetic),
#: "synthetic.mp4" (the synthetic head rendered to a video and captured as a real clip:
#: MediaPipe, the clip-built face model, the pose fit) or a file under ../shared/data
ROWS = {
    "synthetic": ("synthetic", [], None),
    "synthetic_pose": ("synthetic", ["refiner=pose"], None),
    "synthetic_full": ("synthetic", ["refiner=full"], None),
    "synthetic_noisy": ("synthetic", [], (2.0, 5.0)),
    "synthetic_noisy_pose": ("synthetic", ["refiner=pose"], (2.0, 5.0)),
    "synthetic_by_angle": ("synthetic", ["data.held_out=yaw"], None),
    "synthetic_video": ("synthetic.mp4", [], None),
    "carphone": ("carphone.mp4", [], None),
    "carphone_no_prior": ("carphone.mp4", ["train.face_prior=0"], None),
    "carphone_no_seat_prior": ("carphone.mp4", ["train.face_prior_seats=[]"], None),
    "carphone_mirror_02": ("carphone.mp4", ["train.mirror=0.2"], None),
    "carphone_no_prior_full": ("carphone.mp4", ["train.face_prior=0", "refiner=full"], None),
    "carphone_full": ("carphone.mp4", ["refiner=full"], None),
    "carphone_mirror": ("carphone.mp4", ["train.mirror=0.5"], None),
    "carphone_blendshapes": ("carphone.mp4", ["data.codes=blendshapes"], None),
    "carphone_128": ("carphone.mp4", ["data.image_size=128"], None),
    "single_face": ("single_face.mp4", [], None),
    "single_face_no_prior": ("single_face.mp4", ["train.face_prior=0"], None),
    "single_face_no_seat_prior": ("single_face.mp4", ["train.face_prior_seats=[]"], None),
    "synthetic_narrow": ("synthetic", ["data.yaw_range=10"], None),
    "synthetic_narrow_mirror": ("synthetic", ["data.yaw_range=10", "train.mirror=0.5"], None),
    "single_face_full": ("single_face.mp4", ["refiner=full"], None),
}
KEYS = ["train_steps", "train_psnr", "psnr_val", "ssim_val", "psnr_masked_val",
        "psnr_face_val", "psnr_hair_val", "psnr_border_val", "psnr_background_val",
        "psnr_novel", "ssim_novel", "ms_per_frame", "coverage_yaw_deg", "seat_depth_error_mm_max", "train_color_saturation",
        "psnr_right_val", "psnr_ttf_val", "camera_error_deg_before", "camera_error_deg_after",
        "camera_error_mm_before", "camera_error_mm_after", "minutes"]


def perturbed_copy(dataset: Path, out: Path, deg: float, mm: float, seed: int = 0) -> Path:
    """A copy of ``dataset`` whose train cameras are each turned by ``deg`` about a random axis
    and moved ``mm`` in a random direction (the head frame)."""
    from scipy.spatial.transform import Rotation

    if out.exists():
        shutil.rmtree(out)
    shutil.copytree(dataset, out)
    index = out / "dataset.json"
    meta = json.loads(index.read_text())
    rng = np.random.default_rng(seed)
    for frame in meta["frames"]:
        if frame["split"] != "train":
            continue
        axis = rng.normal(size=3)
        step = rng.normal(size=3)
        delta = np.eye(4)
        delta[:3, :3] = Rotation.from_rotvec(np.radians(deg) * axis / np.linalg.norm(axis)
                                             ).as_matrix()
        delta[:3, 3] = 1e-3 * mm * step / np.linalg.norm(step)
        frame["camera_to_head"] = (delta @ np.asarray(frame["camera_to_head"])).tolist()
    index.write_text(json.dumps(meta))
    return out


def camera_errors(checkpoint: Path, dataset: Path):
    """Train cameras against the truth, as given and after the checkpoint's refiner:
    (deg before, deg after, mm before, mm after), the head frame aligned away."""
    import torch

    from framework.core import checkpoint as ckpt
    from framework.core.discovery import load_plugins
    from framework.core import registry
    from framework.data.dataset import Dataset
    from framework.geometry.camera_agreement import camera_agreement
    from framework.geometry.rigid import invert_rigid

    load_plugins()
    data = Dataset.load(dataset)
    truth = data.meta["ground_truth"]
    true_c2h = {i: np.asarray(c) for i, c in zip(truth["frame_ids"], truth["camera_to_head"])}
    ids = data.ids("train")
    given = torch.tensor(data.cameras("train"), dtype=torch.float32)
    saved = ckpt.load(checkpoint)
    refiner = registry.build("refiner", saved["refiner_config"], where="refiner",
                             frames=len(ids), code_dim=data.expression_dim)
    refiner.load_state_dict(saved["refiner"])
    with torch.no_grad():
        refined = refiner.cameras(torch.arange(len(ids)), given).double().numpy()
    true = np.stack([true_c2h[int(i)] for i in ids])
    before = camera_agreement(np.asarray(invert_rigid(given.double().numpy())),
                              np.asarray(invert_rigid(true)))
    after = camera_agreement(np.asarray(invert_rigid(refined)), np.asarray(invert_rigid(true)))
    return (before["rotation_error_deg_mean"], after["rotation_error_deg_mean"],
            before["translation_error_mm_mean"], after["translation_error_mm_mean"])


def run_row(name: str, preset: str, out: Path, extra, field: str = "", seed: int = 0) -> dict:
    from tests.conftest import run_cli

    clip, overrides, perturb = ROWS[name]
    overrides = overrides + ([f"field={field}"] if field else []) + \
        ([f"seed={seed}"] if seed else [])
    label = name + (f"@{field}" if field else "") + (f"_seed{seed}" if seed else "")
    run_dir = out / label
    if run_dir.exists():
        shutil.rmtree(run_dir)
    if clip == "synthetic":
        data = ["data=synthetic"]
    elif clip == "synthetic.mp4":
        from bench.capture_cameras import synthetic_video

        video = out / "synthetic.mp4"
        if not video.exists():
            synthetic_video(video, frames=120, yaw=40.0)
        data = ["data=video", f"data.source={video}", "pose.fov_deg=55"]
    else:
        data = ["data=video", f"data.source={SHARED / clip}"]
    common = [*data, f"preset={preset}", f"data.cache_dir={out / 'cache'}", *extra]
    started = time.perf_counter()
    if perturb:
        prep = out / f"{name}_preprocess"
        proc = run_cli("task=preprocess", *common, f"hydra.run.dir={prep}",
                       f"data.dataset_dir={prep / 'dataset'}", cwd=REPO, timeout=3600)
        if proc.returncode:
            raise SystemExit(f"{name}: preprocess failed: {proc.stderr[-1500:]}")
        noisy = perturbed_copy(prep / "dataset", out / f"{name}_dataset", *perturb)
        common.append(f"train.dataset={noisy}")
    proc = run_cli(*common, *overrides, f"hydra.run.dir={run_dir}", cwd=REPO, timeout=3600)
    if proc.returncode:
        raise SystemExit(f"{name}: main job failed: {proc.stderr[-1500:]}")
    metrics = json.loads((run_dir / "metrics.json").read_text())
    metrics["minutes"] = (time.perf_counter() - started) / 60
    if perturb:
        (metrics["camera_error_deg_before"], metrics["camera_error_deg_after"],
         metrics["camera_error_mm_before"], metrics["camera_error_mm_after"]) = \
            camera_errors(run_dir / "train" / "checkpoint.pt", noisy)
    return {"row": label, "clip": clip, "field": field or "nerf", "seed": seed,
            "overrides": overrides + extra, "perturb": perturb,
            **{k: metrics.get(k) for k in KEYS}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", default="synthetic,carphone,single_face")
    parser.add_argument("--preset", default="balanced")
    parser.add_argument("--out", type=Path, default=REPO / "bench/results/quality")
    parser.add_argument("--fields", default="",
                        help="comma-separated fields; each row runs once per field")
    parser.add_argument("--seeds", default="0", help="comma-separated seeds per row")
    parser.add_argument("--list", action="store_true", help="list the rows and exit")
    parser.add_argument("overrides", nargs="*", help="extra overrides for every row")
    args = parser.parse_args()
    if args.list:
        for name, (clip, overrides, perturb) in ROWS.items():
            print(f"{name:24s} {clip:18s} {' '.join(overrides)} {perturb or ''}")
        return
    names = args.rows.split(",")
    unknown = [n for n in names if n not in ROWS]
    if unknown:
        raise SystemExit(f"unknown rows {unknown}; --list shows them")
    args.out.mkdir(parents=True, exist_ok=True)
    from tqdm import tqdm

    runs = [(name, field, int(seed)) for name in names for seed in args.seeds.split(",")
            for field in (args.fields.split(",") if args.fields else [""])]
    rows = []
    for name, field, seed in tqdm(runs, desc="quality", unit="row"):
        rows.append(run_row(name, args.preset, args.out, args.overrides, field, seed))
        (args.out / "quality.json").write_text(json.dumps(rows, indent=2))
    print(table(rows))
    sheet(rows, args.out, args.out / "quality.png")


def table(rows) -> str:
    def cell(v):
        return "" if v is None else f"{v:.2f}" if isinstance(v, float) else str(v)

    keys = [k for k in KEYS if any(r.get(k) is not None for r in rows)]
    lines = ["| row | field | " + " | ".join(keys) + " |", "|---" * (len(keys) + 2) + "|"]
    lines += ["| " + r["row"] + " | " + r.get("field", "nerf") + " | " +
              " | ".join(cell(r.get(k)) for k in keys) + " |" for r in rows]
    return "\n".join(lines)


def sheet(rows, out: Path, path: Path) -> None:
    """Each row: its held-out side-by-side, then its seat views."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(rows), 2, figsize=(14, 2.2 * len(rows)), squeeze=False,
                             gridspec_kw={"width_ratios": [1, 2]})
    for (a, b), row in zip(axes, rows):
        run = out / row["row"]
        for ax, image in ((a, run / "evaluate" / "error_regions.png"),
                          (b, run / "render" / "seats.png")):
            if image.exists():
                ax.imshow(plt.imread(image))
            ax.set_axis_off()
        a.set_title(f"{row['row']}: held-out {row['psnr_val']:.2f} dB", fontsize=8, loc="left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    main()
