"""Real-time inference on CPU (issue 8): the baseline render and each optimisation, side by side.

One run, one trained avatar (and its bake, ``task=bake``), the dataset's held-out cameras at
``--size`` (224): per configuration the ms per view (median, p95; configurations interleaved
frame by frame so the shared machine's load drifts over all of them alike), samples per pixel,
the Table-4.1 profile (``PROFILER.frame()``), PSNR against the baseline's render at ``--size``,
and PSNR against the held-out truth at the dataset's own size. Then the live frame: detect
(MediaPipe on a real clip) + pose (``landmark`` on the dataset's landmarks) + two seat views,
with and without the previous frame's dilated mask, p50/p95.

    python bench/realtime.py --checkpoint run/checkpoint.pt --baked bake/baked.pt \
        [--onnx export/onnx] [--compile] [--size 224] [--frames 8]

Writes bench/results/realtime.json and realtime.png (ms per view, stacked by category).
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import time
from pathlib import Path
from typing import Callable, Dict, List

import numpy as np
import torch

from framework.core.profiling import CATEGORIES, PROFILER

RESULTS = Path(__file__).parent / "results"


def _psnr(a: torch.Tensor, b: torch.Tensor) -> float:
    mse = torch.mean((a - b) ** 2).item()
    return 10 * math.log10(1.0 / max(mse, 1e-12))


def _p95(values: List[float]) -> float:
    return float(np.percentile(values, 95))


def configurations(args, plain, baked, warped) -> Dict[str, Callable]:
    """name -> render(view, mask=None) -> outputs, each a (graph, render options) pair."""
    from framework.inference.acceleration import render_view_fast

    def fast(avatar, **opts):
        def render(view, mask=None):
            return render_view_fast(avatar.graph, view.K, view.camera_to_head, view.height,
                                    view.width, view.code, avatar.background, mask=mask, **opts)
        return render

    def unoptimised(avatar):
        def render(view, mask=None):
            return avatar.graph.render_view(view.K, view.camera_to_head, view.height, view.width,
                                            view.code, avatar.background)
        return render

    out = {"baseline": unoptimised(plain), "cull": fast(plain, cull=True),
           "baked": unoptimised(baked), "baked+cull": fast(baked, cull=True),
           "baked+cull+warp-grid": fast(warped, cull=True),
           "baked+cull+warp-grid+half-res": fast(warped, cull=True, scale=2)}
    if args.onnx:
        from framework.inference.avatar import load_avatar
        from framework.inference.onnx_export import use_backend

        onnx = load_avatar(args.checkpoint)
        use_backend(onnx, "onnx", args.onnx)
        out["onnx+cull"] = fast(onnx, cull=True)
    if args.compile:
        from framework.inference.avatar import load_avatar

        compiled = load_avatar(args.baked)
        field = compiled.graph.field
        field.lookup = torch.compile(field.lookup, dynamic=True)
        field.density = torch.compile(field.density, dynamic=True)
        out["baked+cull+compile"] = fast(compiled, cull=True)
    return out


def time_views(renders: Dict[str, Callable], views, frames: int) -> Dict[str, Dict]:
    """Interleaved timing (profiler off), then one profiled pass per configuration."""
    results = {name: {"ms": [], "spp": [], "images": []} for name in renders}
    for name, render in renders.items():  # warm-up (lazy allocations, compilation)
        render(views[0])
    for k in range(frames):
        view = views[k % len(views)]
        for name, render in renders.items():
            start = time.perf_counter()
            out = render(view)
            results[name]["ms"].append(1000 * (time.perf_counter() - start))
            results[name]["spp"].append(out["samples_per_ray"].mean().item())
            if k < len(views):
                results[name]["images"].append(out["rgb"])
    PROFILER.enabled = True
    try:
        for name, render in renders.items():
            PROFILER.frames.clear()
            for view in views[:min(2, len(views))]:
                with PROFILER.frame():
                    render(view)
            results[name]["profile"] = {k: v["mean_ms"] for k, v in PROFILER.summary().items()}
    finally:
        PROFILER.enabled = False
    return results


def quality_vs_truth(renders: Dict[str, Callable], native_views) -> Dict[str, float]:
    return {name: float(np.mean([_psnr(render(v)["rgb"], v.truth) for v in native_views]))
            for name, render in renders.items()}


def live_frames(args, baked, dataset, frames: int) -> Dict[str, Dict[str, float]]:
    """detect + pose + two seat views per frame; the seat views plain-culled or also masked by
    the previous frame's dilated opacity (PSNR of the masked views against the unmasked)."""
    from framework.core import registry
    from framework.geometry.cameras import round_table_seats
    from framework.inference.acceleration import dilated_mask, render_view_fast, use_warp_grid

    use_warp_grid(baked.graph)
    detect_ms: List[float] = []
    model = Path(args.landmark_model)
    if model.is_file() and Path(args.clip).is_file():
        from framework.data.landmarks.mediapipe import MediaPipeLandmarks
        from framework.data.video import VideoSource

        landmarker = MediaPipeLandmarks(model, 0.5, 0.5, blendshapes=False)
        images = [f.image for f in VideoSource(args.clip, max_frames=frames + 1)]
        landmarker.detect(images[0])
        for image in images[1:]:
            start = time.perf_counter()
            landmarker.detect(image)
            detect_ms.append(1000 * (time.perf_counter() - start))
    pose = registry.build("pose", {"name": "landmark"}, where="pose",
                          face_model=str(dataset.face_model_path))
    landmarks, Ks = dataset.landmarks(), dataset.intrinsics()
    seats = round_table_seats(6, 0.6, 0.0, fov=30.0, image_size=(args.size, args.size))
    seats = [seats[1], seats[3]]
    g, bg, device = baked.graph, baked.background, baked.device
    cams = [(torch.as_tensor(K, dtype=torch.float32), torch.as_tensor(c, dtype=torch.float32))
            for K, c in seats]
    rows: Dict[str, Dict[str, List[float]]] = {m: {"pose": [], "views": []}
                                              for m in ("cull", "cull+mask")}
    masks: List = [None, None]
    psnrs: List[float] = []
    n = min(frames, len(landmarks))
    for i in range(n):
        for mode in rows:
            start = time.perf_counter()
            obs = pose.estimate(landmarks[i], Ks[i].astype(np.float64))
            code = baked.normalise(torch.as_tensor(np.asarray(obs.expression), dtype=torch.float32))
            rows[mode]["pose"].append(1000 * (time.perf_counter() - start))
            start = time.perf_counter()
            outs = [render_view_fast(g, K, c2h, args.size, args.size, code.to(device), bg,
                                     mask=masks[s] if mode == "cull+mask" else None)
                    for s, (K, c2h) in enumerate(cams)]
            rows[mode]["views"].append(1000 * (time.perf_counter() - start))
            if mode == "cull":
                reference = [o["rgb"] for o in outs]
            else:
                psnrs += [_psnr(o["rgb"], r) for o, r in zip(outs, reference)]
                masks = [dilated_mask(o["opacity"], args.mask_radius) for o in outs]
    detect = detect_ms or [0.0]
    result = {}
    for mode, r in rows.items():
        total = [detect[i % len(detect)] + p + v for i, (p, v) in enumerate(zip(r["pose"],
                                                                               r["views"]))]
        result[mode] = {"detect_ms_median": statistics.median(detect),
                        "pose_ms_median": statistics.median(r["pose"]),
                        "two_views_ms_median": statistics.median(r["views"]),
                        "frame_ms_median": statistics.median(total), "frame_ms_p95": _p95(total)}
    result["cull+mask"]["psnr_vs_unmasked"] = float(np.mean(psnrs[2:])) if len(psnrs) > 2 \
        else float("nan")  # the first frame has no mask yet
    result["detect_measured"] = bool(detect_ms)
    return result


def table(rows: Dict[str, Dict]) -> str:
    cats = list(CATEGORIES)
    head = ("| configuration | ms/view median | p95 | samples/pixel | PSNR vs baseline (dB) | "
            "held-out PSNR (dB) | " + " | ".join(cats) + " |")
    lines = [head, "|" + "---|" * (6 + len(cats))]
    for name, r in rows.items():
        prof = r["profile"]
        lines.append(f"| {name} | {r['ms_median']:.1f} | {r['ms_p95']:.1f} | "
                     f"{r['samples_per_pixel']:.2f} | {r['psnr_vs_baseline']:.2f} | "
                     f"{r['psnr_held_out']:.2f} | " +
                     " | ".join(f"{prof.get(c, 0.0):.1f}" for c in cats) + " |")
    return "\n".join(lines)


def plot(rows: Dict[str, Dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(rows)
    fig, ax = plt.subplots(figsize=(9, 4.5))
    bottom = np.zeros(len(names))
    for cat in CATEGORIES:
        ms = np.array([rows[n]["profile"].get(cat, 0.0) for n in names])
        ax.bar(names, ms, bottom=bottom, label=cat)
        bottom += ms
    ax.plot(names, [rows[n]["ms_median"] for n in names], "k_", markersize=30,
            label="median ms/view (unprofiled)")
    ax.axhline(50, color="r", linestyle="--", label="50 ms target")
    ax.set_ylabel("ms per view")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    plt.setp(ax.get_xticklabels(), rotation=20, ha="right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> None:
    from framework.inference.avatar import load_avatar
    from framework.data.dataset import Dataset
    from framework.core.io import atomic_path, write_json
    from framework.inference.acceleration import use_warp_grid
    from framework.tasks.bench import dataset_views

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", required=True)
    parser.add_argument("--baked", required=True)
    parser.add_argument("--onnx", help="directory written by task=export")
    parser.add_argument("--compile", action="store_true", help="also torch.compile the lookups")
    parser.add_argument("--size", type=int, default=224)
    parser.add_argument("--frames", type=int, default=8)
    parser.add_argument("--live-frames", type=int, default=10)
    parser.add_argument("--mask-radius", type=int, default=4)
    parser.add_argument("--threads", type=int, default=2)
    shared = Path(__file__).resolve().parents[2] / "shared" / "data"
    parser.add_argument("--landmark-model", default=str(shared / "face_landmarker.task"))
    parser.add_argument("--clip", default=str(shared / "single_face.mp4"))
    parser.add_argument("--out", default=str(RESULTS / "realtime"))
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    plain, baked = load_avatar(args.checkpoint), load_avatar(args.baked)
    dataset = Dataset.load(plain.dataset)
    views = dataset_views(dataset, plain.normalise, plain.background, args.size, "cpu")
    native = dataset_views(dataset, plain.normalise, plain.background, 0, "cpu")
    warped = load_avatar(args.baked)
    use_warp_grid(warped.graph)
    renders = configurations(args, plain, baked, warped)
    timed = time_views(renders, views, args.frames)
    truth = quality_vs_truth(renders, native)
    base = timed["baseline"]["images"]
    rows = {}
    for name, r in timed.items():
        rows[name] = {"ms_median": statistics.median(r["ms"]), "ms_p95": _p95(r["ms"]),
                      "samples_per_pixel": float(np.mean(r["spp"])),
                      "psnr_vs_baseline": float(np.mean([_psnr(a, b) for a, b in
                                                         zip(r["images"], base)])),
                      "psnr_held_out": truth[name], "profile": r["profile"]}
    live = live_frames(args, baked, dataset, args.live_frames)
    load = os.getloadavg()
    info = {"machine": f"{os.cpu_count()} CPU cores, torch {torch.__version__}, "
                       f"{args.threads} threads", "date": time.strftime("%Y-%m-%d %H:%M UTC",
                                                                       time.gmtime()),
            "load_average_after": load, "size": args.size, "frames": args.frames,
            "views": len(views), "checkpoint": args.checkpoint, "baked": args.baked,
            "baked_vertices": baked.graph.field.stored_vertices,
            "dataset_size": list(dataset.image_size)}
    print(f"{info['machine']}; load average {load[0]:.1f}; {len(views)} held-out views at "
          f"{args.size}^2 (held-out PSNR at {dataset.image_size[0]}^2)")
    print(table(rows))
    print("\nlive frame (detect + pose + two seat views, baked + cull + warp grid):")
    for mode in ("cull", "cull+mask"):
        r = live[mode]
        extra = f", PSNR vs unmasked {r['psnr_vs_unmasked']:.2f} dB" if "psnr_vs_unmasked" in r \
            else ""
        print(f"  {mode}: detect {r['detect_ms_median']:.1f} + pose {r['pose_ms_median']:.1f} + "
              f"views {r['two_views_ms_median']:.1f} ms; frame median "
              f"{r['frame_ms_median']:.1f}, p95 {r['frame_ms_p95']:.1f} ms{extra}")
    out = Path(args.out)
    write_json(out.with_suffix(".json"), {"info": info, "views": rows, "live": live})
    with atomic_path(out.with_suffix(".png")) as tmp:
        plot(rows, tmp, f"{args.size}^2 view, {info['machine']}, load {load[0]:.1f}, "
                        f"{info['date']}")
    print(f"wrote {out.with_suffix('.json')} and {out.with_suffix('.png')}")


if __name__ == "__main__":
    main()
