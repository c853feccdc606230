"""The page's draw of each kind of web package, side by side in one headless Chromium: a baked
NeRF (ray-marched in a fragment shader, page/avatar.js) against a Gaussian head (splatted,
page/splats.js), both with their deformer through ONNX Runtime Web (page/deformer.js).

Each ``--avatar name=checkpoint`` is exported as ``task=export export.format=web`` does
(``export_web``), served by the page's own routes and drawn at the first remote seat of the
default table (``render.*``), at ``--size``, for ``--frames`` codes (the zero code, then normal
codes of spread ``--spread``: the codes a call sends are normalised), the packages taking turns
frame by frame so that both meet the same machine. Per draw the page reports (``state.lastMs``)
the frame's work (``setFrame``: the deformer graph, the mesh and the splats' placement) and the
draw itself, timed to the pixels read back (``readPixels`` waits for the GPU -- SwiftShader's
CPU here -- to finish, unlike ``gl.finish``). Every draw is compared with the framework's own
render of the same code and camera (the fused marcher or the rasteriser): PSNR.

    python bench/web_draw.py --avatar nerf=<baked.pt> --avatar gaussians=<checkpoint.pt>

Prints a table; writes ``web_draw.json`` (per draw values, the machine, its load, the browser's
renderer) and ``web_draw.png`` (each package's page draw, the framework's, their difference x10)
under ``--out``.
"""

from __future__ import annotations

import argparse
import base64
import contextlib
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # the tests' browser machinery

from tests.browser import chromium, page_until  # noqa: E402


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--avatar", action="append", required=True, metavar="NAME=CHECKPOINT",
                   help="a baked or Gaussian checkpoint, drawn under NAME (repeat)")
    p.add_argument("--size", type=int, default=224)
    p.add_argument("--frames", type=int, default=12, help="draws per package (>= 2)")
    p.add_argument("--spread", type=float, default=0.5, help="std of the normalised codes")
    p.add_argument("--out", default=str(REPO / "outputs" / "bench" / "web_draw"))
    args = p.parse_args(argv)
    avatars = {}
    for item in args.avatar:
        name, _, path = item.partition("=")
        if not name or not Path(path).is_file():
            p.error(f"--avatar {item!r}: expected NAME=<an existing checkpoint>")
        avatars[name] = Path(path)
    if args.frames < 2 or not 8 <= args.size <= 1024:
        p.error("--frames must be >= 2 and --size in [8, 1024]")
    return args, avatars


def framework_view(avatar, camera, code, size):
    """The framework's render of ``code`` at ``camera`` (fused marcher or rasteriser)."""
    import torch

    from framework.core.config import InferenceConfig

    renderer = avatar.renderer(InferenceConfig(kernels="warp"))
    K, c2h = (torch.as_tensor(camera[k], dtype=torch.float32) for k in ("K", "camToHead"))
    rgb = renderer.render_view(K, c2h, size, size, renderer.prepare(code))["rgb"]
    return rgb.clamp(0, 1).numpy(), renderer.path_report()


def psnr(a, b):
    return float(-10 * np.log10(max(float(np.mean((a - b) ** 2)), 1e-20)))


def main(argv=None) -> int:
    import torch

    from framework.core.config import RenderConfig
    from framework.inference.web.package import export_web, read_package
    from framework.inference.web.server import page_cameras, serving
    from framework.rendering.avatar import load_avatar

    args, paths = parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    load = os.getloadavg()[0]
    rows, truths, shown = {}, {}, {}
    camera = page_cameras(["them"], RenderConfig(), args.size)["them"]
    for name, path in paths.items():
        avatar = load_avatar(path)
        folder = out / "packages" / name
        size = export_web(avatar, folder)
        gen = torch.Generator().manual_seed(0)
        codes = torch.randn(args.frames, avatar.graph.code_dim, generator=gen) * args.spread
        codes[0] = 0.0
        truth = [framework_view(avatar, camera, c, args.size) for c in codes]
        manifest = read_package(folder).manifest
        rows[name] = {"checkpoint": str(path), "kind": manifest["kind"],
                      "package_bytes": size["package_bytes"], "path": truth[0][1],
                      "splats": manifest.get("splats", {}).get("count"),
                      "baked_rows": manifest.get("baked", {}).get("rows"),
                      "deformer": manifest["deformer"], "codes": codes.tolist(),
                      "frame_ms": [], "draw_ms": [], "project_ms": [], "psnr": []}
        truths[name] = [t[0] for t in truth]
    with contextlib.ExitStack() as stack:  # the servers' loops start before Playwright's
        urls = {name: stack.enter_context(serving(out / "packages" / name)) for name in paths}
        context = stack.enter_context(chromium())
        pages = {}
        for name, url in urls.items():
            page = context.new_page()
            started = time.perf_counter()
            page.goto(url)
            page_until(page, "() => window.roundtable.ready || window.roundtable.error",
                       f"{name}'s page", timeout=300)
            error = page.evaluate("() => window.roundtable.error")
            if error:
                print(f"web_draw: {name}: the page refused the package: {error}")
                return 2
            rows[name]["load_s"] = time.perf_counter() - started
            pages[name] = page
        renderer = pages[next(iter(pages))].evaluate("() => window.roundtable.renderer")
        for i in range(args.frames):  # the packages take turns, frame by frame
            for name, page in pages.items():
                data = page.evaluate(
                    "([c, k, s]) => window.roundtable.seats[0].renderView(c, k, s, s)",
                    [camera, rows[name]["codes"][i], args.size])
                ms = page.evaluate("() => [window.roundtable.lastMs, "
                                   "window.roundtable.seats[0].avatar.lastProject || null]")
                image = np.frombuffer(base64.b64decode(data), np.uint8).reshape(
                    args.size, args.size, 4)[..., :3] / 255.0
                rows[name]["frame_ms"].append(ms[0]["frame"])
                rows[name]["draw_ms"].append(ms[0]["draw"])
                if ms[1]:
                    rows[name]["project_ms"].append(ms[1]["ms"])
                rows[name]["psnr"].append(psnr(image, truths[name][i]))
                if i == args.frames - 1:
                    shown[name] = image
    summary = {}
    print(f"web_draw: {args.size}x{args.size}, {args.frames} draws each (the first, the "
          f"shader's first use, left out of the times); load {load:.2f} before; {renderer}")
    print(f"{'package':<12} {'kind':<7} {'MiB':>5} {'frame ms':>9} {'draw ms':>8} "
          f"{'p95':>7} {'proj ms':>8} {'PSNR dB (min)':>14}")
    for name, r in rows.items():
        frame, draw = np.array(r["frame_ms"][1:]), np.array(r["draw_ms"][1:])
        proj = np.array(r["project_ms"][1:]) if r["project_ms"] else None
        s = {"frame_ms_median": float(np.median(frame)), "draw_ms_median": float(np.median(draw)),
             "draw_ms_p95": float(np.percentile(draw, 95)),
             "project_ms_median": float(np.median(proj)) if proj is not None else None,
             "psnr_min": float(min(r["psnr"])), "psnr_mean": float(np.mean(r["psnr"]))}
        summary[name] = s
        print(f"{name:<12} {r['kind']:<7} {r['package_bytes'] / 2 ** 20:>5.2f} "
              f"{s['frame_ms_median']:>9.1f} {s['draw_ms_median']:>8.1f} {s['draw_ms_p95']:>7.1f} "
              f"{s['project_ms_median'] if proj is not None else float('nan'):>8.1f} "
              f"{s['psnr_mean']:>7.1f} ({s['psnr_min']:.1f})")
    result = {"size": args.size, "frames": args.frames, "spread": args.spread,
              "load_before": load, "renderer": renderer, "machine": platform.platform(),
              "cpus": os.cpu_count(), "when": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
              "camera": camera, "rows": rows, "summary": summary}
    (out / "web_draw.json").write_text(json.dumps(result, indent=1))
    _figure(out / "web_draw.png", shown, truths, rows, summary)
    print(f"web_draw: wrote {out / 'web_draw.json'} and {out / 'web_draw.png'}")
    return 0


def _figure(path, shown, truths, rows, summary):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(shown), 3, figsize=(9, 3 * len(shown)), squeeze=False)
    for row, name in zip(axes, shown):
        truth = truths[name][-1]
        for ax, image, title in zip(row, (shown[name], truth,
                                          np.clip(np.abs(shown[name] - truth) * 10, 0, 1)),
                                    (f"{name}: page, {summary[name]['draw_ms_median']:.0f} ms",
                                     f"framework ({rows[name]['path']})",
                                     f"|difference| x10: {rows[name]['psnr'][-1]:.1f} dB")):
            ax.imshow(image)
            ax.set_title(title, fontsize=9)
            ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=100)


if __name__ == "__main__":
    sys.exit(main())
