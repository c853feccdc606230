"""ONNX Runtime vs PyTorch on CPU for a trained avatar: the field per sample count, and frames.

For one checkpoint, side by side in one run (same threads, best and median of ``--repeats``
after a warm-up; on a shared machine the best is the steadier number):

* ``radiance N``: the model part of the graph (dq_grid blend + hash grid + MLPs) on N random
  samples in the scene box, one code, per-frame work prepared (not timed);
* ``frame SxS``: a full ``render_view`` of the middle seat (occupancy marching, early-termination
  density pass, radiance, compositing; per-frame preparation included).

The export is verified first (max abs diff on random samples, in the table's footer).

    python bench/export.py --checkpoint /tmp/rt/tr32/checkpoint.pt
    python bench/export.py --checkpoint ckpt.pt --sizes 65536 --repeats 3 --threads 1

Writes ``bench/results/export.json`` and ``export.png``.
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
from pathlib import Path

import torch
from timing import timed

RESULTS = Path(__file__).parent / "results"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", required=True)
    parser.add_argument("--export-dir", help="reuse an export (default: export to a temp dir)")
    parser.add_argument("--sizes", type=int, nargs="+", default=[65536, 262144])
    parser.add_argument("--view-size", type=int, nargs="+", default=[64, 128])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", default=str(RESULTS / "export.json"))
    args = parser.parse_args()

    from framework.core.config import InferenceConfig
    from framework.rendering.avatar import load_avatar
    from framework.inference.onnx_export import OnnxRadiance, export_onnx, random_samples, verify
    from framework.geometry.cameras import round_table_seats
    from framework.core.io import write_json

    torch.set_num_threads(args.threads)
    avatar = load_avatar(args.checkpoint)
    graph = avatar.graph
    export_seconds = None
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(args.export_dir or tmp)
        if not args.export_dir:
            export_seconds = export_onnx(graph, root, verify_samples=65536)["export_seconds"]
        onnx = OnnxRadiance(root, threads=args.threads)
        onnx.check_matches(graph)
        check = verify(graph, onnx, 65536, seed=7)
        rows = []
        for n in args.sizes:
            s = random_samples(graph, n, seed=n)
            codes = s["code"].expand(n, -1)
            frame, state = graph.prepare(s["code"]), onnx.frame_state(s["code"])
            with torch.no_grad():
                t = timed(lambda: graph.radiance(s["x"], s["dirs"], codes, frame), args.repeats)
                o = timed(lambda: onnx.radiance(s["x"], s["dirs"], codes, state), args.repeats)
            rows.append({"case": f"radiance {n // 1024}k", "samples": n, "torch_ms": 1e3 * t[0],
                         "onnx_ms": 1e3 * o[0], "torch_min_ms": 1e3 * t[1],
                         "onnx_min_ms": 1e3 * o[1]})
        code = avatar.normalise(torch.zeros(graph.code_dim))
        for size in args.view_size:
            K, c2h = (torch.as_tensor(m, dtype=torch.float32) for m in
                      round_table_seats(6, 0.6, 0.0, 30.0, (size, size))[2])

            def frame():
                renderer = avatar.renderer(InferenceConfig())
                return renderer.render_view(K, c2h, size, size, renderer.prepare(code))

            graph.use_radiance_backend(None)
            spr = frame()["samples_per_ray"].mean().item()
            t = timed(frame, args.repeats)
            graph.use_radiance_backend(onnx)
            o = timed(frame, args.repeats)
            graph.use_radiance_backend(None)
            rows.append({"case": f"frame {size}x{size}", "samples_per_ray": spr,
                         "torch_ms": 1e3 * t[0], "onnx_ms": 1e3 * o[0],
                         "torch_min_ms": 1e3 * t[1], "onnx_min_ms": 1e3 * o[1]})
    for row in rows:
        row["onnx_over_torch"] = row["onnx_ms"] / row["torch_ms"]
        row["onnx_over_torch_min"] = row["onnx_min_ms"] / row["torch_min_ms"]

    print(f"checkpoint {args.checkpoint}, {args.threads} threads, {args.repeats} runs each "
          f"(best and median), load average {os.getloadavg()[0]:.1f}")
    print(f"{'case':<16}{'torch best':>11}{'onnx best':>11}{'ratio':>7}{'torch med':>11}"
          f"{'onnx med':>10}{'ratio':>7}  ms")
    for row in rows:
        print(f"{row['case']:<16}{row['torch_min_ms']:11.1f}{row['onnx_min_ms']:11.1f}"
              f"{row['onnx_over_torch_min']:7.2f}{row['torch_ms']:11.1f}{row['onnx_ms']:10.1f}"
              f"{row['onnx_over_torch']:7.2f}")
    print(f"verification on 65536 random samples: max |d sigma| {check['sigma_max_abs_diff']:.2e} "
          f"(max sigma {check['sigma_max']:.3g}), max |d rgb| {check['rgb_max_abs_diff']:.2e}")
    write_json(args.out, {
        "rows": rows, "verification": check, "export_seconds": export_seconds,
        "checkpoint": str(args.checkpoint), "threads": args.threads, "repeats": args.repeats,
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                    "load_average": os.getloadavg(), "torch": torch.__version__,
                    "onnxruntime": __import__("onnxruntime").__version__}})
    plot(rows, Path(args.out).with_suffix(".png"), args.threads)
    print(f"wrote {args.out} and {Path(args.out).with_suffix('.png')}")


def plot(rows, path: Path, threads: int) -> None:
    """Grouped bars: torch vs ONNX Runtime ms per case (log scale), ratio on top."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from framework.core.io import atomic_path

    fig, ax = plt.subplots(figsize=(7, 3.5))
    xs = range(len(rows))
    ax.bar([x - 0.2 for x in xs], [r["torch_min_ms"] for r in rows], 0.4,
           label="PyTorch (eager)")
    ax.bar([x + 0.2 for x in xs], [r["onnx_min_ms"] for r in rows], 0.4, label="ONNX Runtime")
    for x, r in zip(xs, rows):
        ax.annotate(f"{r['onnx_over_torch_min']:.2f}x",
                    (x, max(r["torch_min_ms"], r["onnx_min_ms"])),
                    ha="center", va="bottom", fontsize=8)
    ax.set_xticks(list(xs), [r["case"] for r in rows])
    ax.set_yscale("log")
    ax.set_ylabel("ms (best of runs)")
    ax.set_title(f"ONNX Runtime vs PyTorch, CPU, {threads} threads")
    ax.legend()
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
