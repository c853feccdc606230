"""Real-time inference on CPU: the baseline render and each acceleration, side by side.

One run, one trained avatar (and its bake, ``task=bake``), the dataset's held-out cameras at
``--size`` (224). Every configuration is the product's own renderer
(framework/rendering/renderer.py) with one set of ``inference.*`` options -- the options a user
passes to render/evaluate/stream/bench -- so each row is a path users run. Per configuration:
ms per view (median, p95; configurations interleaved view by view so the machine's load drifts
over all of them alike), samples per pixel, the Table-4.1 profile (``PROFILER.frame()``), PSNR
against the baseline's render at ``--size``, and PSNR against the held-out truth at the
dataset's own size. Then the live frame through ``task=stream`` itself (the real
``LiveStream``: detect -> pose -> two seat views at ``--size``), with and without the previous
frame's mask (``inference.mask_radius``), p50/p95, plus MediaPipe's detect time on the real
clip (the synthetic clip's landmarks cost nothing to "detect").

The baked rows also compare the warp grid's lattice (the occupancy grid's own resolution
against ``inference.warp_grid_res``'s coarse ones, ``--lattices``) and, with ``--compare-baked
NAME=PATH``, other bakes of the same avatar (e.g. the unsharpened one against a bake with
``bake.distil.weight_entropy``/``bake.prune_weight``), each through the fused marcher.

    python bench/realtime.py --checkpoint run/checkpoint.pt --baked bake/baked.pt \
        [--compare-baked plain=other/baked.pt] [--fused-only] [--onnx export/onnx] \
        [--compile] [--size 224] [--frames 8]

Writes bench/results/realtime.json and realtime.png (ms per view, stacked by category).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import tempfile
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


def configurations(args, plain, baked) -> Dict[str, Callable]:
    """name -> render(view, mask=None) -> outputs: the product's renderer, one option set each."""
    from framework.core.config import InferenceConfig

    def renderer(avatar, **options):
        r = avatar.renderer(InferenceConfig(**options))

        def render(view, mask=None):
            return r.render_view(view.K, view.camera_to_head, view.height, view.width,
                                 r.prepare(view.code), mask=mask)
        return render

    from framework.rendering.avatar import load_avatar

    off, torch_ = {"cull": False, "warp_grid": False}, {"kernels": "torch"}
    out = {"baseline": renderer(plain, **off, **torch_)}
    if not args.fused_only:
        out.update({"cull": renderer(plain, warp_grid=False, **torch_),
                    "cull+warp-grid": renderer(plain, **torch_),
                    "cull+warp-grid+warp-kernels": renderer(plain),
                    "baked": renderer(baked, **off, **torch_),
                    "baked+cull": renderer(baked, warp_grid=False, **torch_),
                    "baked+cull+warp-grid": renderer(baked, **torch_)})
    # the warp grid's lattice: the occupancy grid's own (one vertex set per occupied cell)
    # against coarse ones (inference.warp_grid_res; the default is the plain row)
    out["baked+cull+warp-grid@occupancy-res+warp-kernels"] = renderer(baked, warp_grid_res=None)
    for res in args.lattices:
        out[f"baked+cull+warp-grid@{res}+warp-kernels"] = renderer(baked, warp_grid_res=res)
    out["baked+cull+warp-grid+warp-kernels"] = renderer(baked)
    out["baked+cull+warp-grid+warp-kernels+half-res"] = renderer(baked, scale=2)
    for spec in args.compare_baked:  # other bakes of the same avatar (e.g. unsharpened)
        name, _, path = spec.partition("=")
        out[f"{name}: baked+cull+warp-grid+warp-kernels"] = renderer(load_avatar(path))
    if args.onnx:
        from framework.inference.onnx_export import use_backend

        onnx = load_avatar(args.checkpoint)
        use_backend(onnx, InferenceConfig(backend="onnx", onnx_model=args.onnx))
        out["onnx+cull"] = renderer(onnx, **torch_)
    if args.gaussians:  # another representation of the same head: field=gaussians
        out["gaussians (rasterise)"] = renderer(load_avatar(args.gaussians))
    if args.compile:
        compiled = load_avatar(args.baked)
        field = compiled.graph.field
        field.lookup = torch.compile(field.lookup, dynamic=True)
        field.density = torch.compile(field.density, dynamic=True)
        out["baked+cull+warp-grid+compile"] = renderer(compiled)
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


def mediapipe_detect_ms(args, frames: int) -> List[float]:
    """MediaPipe FaceLandmarker (LiteRT) per frame of the real clip, after one warm-up."""
    model, clip = Path(args.landmark_model), Path(args.clip)
    if not (model.is_file() and clip.is_file()):
        return []
    from framework.data.landmarks.mediapipe import MediaPipeLandmarks
    from framework.data.video import VideoSource

    landmarker = MediaPipeLandmarks(model, 0.5, 0.5, blendshapes=False)
    images = [f.image for f in VideoSource(str(clip), max_frames=frames + 1)]
    landmarker.detect(images[0])
    times = []
    for image in images[1:]:
        start = time.perf_counter()
        landmarker.detect(image)
        times.append(1000 * (time.perf_counter() - start))
    return times


def live_frames(args, frames: int, avatar: str,
                modes=(("cull+warp-grid", 0), ("cull+warp-grid+mask", None))
                ) -> Dict[str, Dict[str, float]]:
    """The live frame through ``task=stream`` on ``avatar``'s synthetic clip (two seat views
    at ``--size``, every frame processed), without and with the previous frame's mask (None:
    ``--mask-radius``); MediaPipe's detect time on the real clip is added per frame
    (``frame_ms_*``)."""
    from hydra import compose, initialize_config_module

    from framework.core import registry
    from framework.core.discovery import load_plugins

    load_plugins()
    detect = mediapipe_detect_ms(args, frames)
    result: Dict[str, Dict[str, float]] = {}
    for mode, radius in modes:
        radius = args.mask_radius if radius is None else radius
        overrides = ["task=stream", f"avatar={avatar}", "stream.size="
                     f"{args.size}", "stream.views=[2,4]", f"stream.max_frames={frames}",
                     "stream.realtime=false", "stream.write_video=false",
                     f"inference.mask_radius={radius}", *args.data]
        with initialize_config_module("conf", version_base="1.3"):
            cfg = compose("config", overrides=overrides)
        with tempfile.TemporaryDirectory() as tmp:
            stats = registry.build("task", cfg.task).run(cfg, Path(tmp))
            log = json.loads((Path(tmp) / "stream_frames.json").read_text())
        row = {k: v for k, v in stats.items() if k.endswith(("_p50", "_p95"))}
        if detect:  # each processed frame plus one measured MediaPipe detect, in turn
            totals = [f["ms"]["total"] + detect[i % len(detect)]
                      for i, f in enumerate(x for x in log if x["ms"])]
            row["detect_mediapipe_ms_median"] = statistics.median(detect)
            row["frame_ms_p50"] = float(np.percentile(totals, 50))
            row["frame_ms_p95"] = _p95(totals)
        result[mode] = row
    result["detect_measured"] = bool(detect)
    return result


def table(rows: Dict[str, Dict]) -> str:
    cats = list(CATEGORIES)
    head = ("| configuration | field | ms/view median | p95 | samples (splats) per pixel | "
            "PSNR vs baseline (dB) | held-out PSNR (dB) | " + " | ".join(cats) + " |")
    lines = [head, "|" + "---|" * (7 + len(cats))]
    for name, r in rows.items():
        prof = r["profile"]
        lines.append(f"| {name} | {r['field']} | {r['ms_median']:.1f} | {r['ms_p95']:.1f} | "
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
    ax.axhline(33, color="r", linestyle="--", label="33 ms target")
    ax.set_ylabel("ms per view")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    plt.setp(ax.get_xticklabels(), rotation=20, ha="right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> None:
    from framework.rendering.avatar import load_avatar
    from framework.core.io import atomic_path, write_json
    from framework.inference.frame_profile import dataset_views

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", required=True)
    parser.add_argument("--baked", required=True)
    parser.add_argument("--onnx", help="directory written by task=export")
    parser.add_argument("--compile", action="store_true", help="also torch.compile the lookups")
    parser.add_argument("--gaussians", help="a field=gaussians checkpoint trained on the same "
                                            "dataset: its rasterised views and live frame")
    parser.add_argument("--compare-baked", nargs="*", default=[], metavar="NAME=PATH",
                        help="other bakes of the same avatar, one fused row each")
    parser.add_argument("--lattices", nargs="*", type=int, default=[16, 64],
                        help="warp-grid lattice resolutions to compare with the default")
    parser.add_argument("--fused-only", action="store_true",
                        help="only the torch baseline and the fused rows (skip the slow "
                             "torch accelerations)")
    parser.add_argument("--size", type=int, default=224)
    parser.add_argument("--frames", type=int, default=8)
    parser.add_argument("--live-frames", type=int, default=10)
    parser.add_argument("--mask-radius", type=int, default=4)
    parser.add_argument("--threads", type=int, default=2)
    shared = Path(__file__).resolve().parents[2] / "shared" / "data"
    parser.add_argument("--landmark-model", default=str(shared / "face_landmarker.task"))
    parser.add_argument("--clip", default=str(shared / "single_face.mp4"))
    parser.add_argument("--data", nargs="*", default=[],
                        help="overrides that regenerate the avatar's synthetic clip for the "
                             "live frame (default: the main job's data=synthetic)")
    parser.add_argument("--out", default=str(RESULTS / "realtime"))
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    plain, baked = load_avatar(args.checkpoint), load_avatar(args.baked)
    dataset = plain.training_dataset()
    views = dataset_views(dataset, plain.normalise, plain.background, args.size, "cpu")
    native = dataset_views(dataset, plain.normalise, plain.background, 0, "cpu")
    renders = configurations(args, plain, baked)
    timed = time_views(renders, views, args.frames)
    truth = quality_vs_truth(renders, native)
    base = timed["baseline"]["images"]
    field_of = {name: "gaussians" if name.startswith("gaussians") else
                "baked" if "baked" in name else "nerf" for name in timed}
    rows = {}
    for name, r in timed.items():
        rows[name] = {"field": field_of[name],
                      "ms_median": statistics.median(r["ms"]), "ms_p95": _p95(r["ms"]),
                      "samples_per_pixel": float(np.mean(r["spp"])),
                      "psnr_vs_baseline": float(np.mean([_psnr(a, b) for a, b in
                                                         zip(r["images"], base)])),
                      "psnr_held_out": truth[name], "profile": r["profile"]}
    live = live_frames(args, args.live_frames, args.baked)
    if args.gaussians:
        live.update({f"gaussians: {mode}": row for mode, row in live_frames(
            args, args.live_frames, args.gaussians, (("rasterise", 0),)).items()
            if isinstance(row, dict)})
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
    print("\nlive frame through task=stream (baked, and the Gaussian head where given; detect "
          "+ pose + two seat views):")
    for mode, r in live.items():
        if not isinstance(r, dict):
            continue
        extra = (f"; with MediaPipe detect {r['detect_mediapipe_ms_median']:.1f} ms: frame "
                 f"p50 {r['frame_ms_p50']:.1f}, p95 {r['frame_ms_p95']:.1f} ms"
                 if "frame_ms_p95" in r else "")
        print(f"  {mode}: pose p50 {r.get('pose_ms_p50', 0):.1f}, render p50 "
              f"{r['render_ms_p50']:.1f} / p95 {r['render_ms_p95']:.1f}, total p95 "
              f"{r['total_ms_p95']:.1f} ms{extra}")
    out = Path(args.out)
    write_json(out.with_suffix(".json"), {"info": info, "views": rows, "live": live})
    with atomic_path(out.with_suffix(".png")) as tmp:
        plot(rows, tmp, f"{args.size}^2 view, {info['machine']}, load {load[0]:.1f}, "
                        f"{info['date']}")
    print(f"wrote {out.with_suffix('.json')} and {out.with_suffix('.png')}")


if __name__ == "__main__":
    main()
