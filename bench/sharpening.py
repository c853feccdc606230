"""Sharp density: bakes of one avatar side by side -- samples per pixel against held-out PSNR.

Every bake of the same trained avatar (``task=bake`` with different ``bake.*`` sharpening
options: ``distil.weight_entropy``, ``distil.distortion``, ``prune_weight``,
``early_stop_eps``) renders the
dataset's held-out frames through the product's renderer (the fused marcher, default
``inference.*`` options): the occupied cells it marches through, the samples per pixel at
``--size`` (all pixels, and rays of opacity > 0.5), and the held-out PSNR / SSIM against the
truth at the dataset's own size. ``--early-stop`` also renders each bake with other
early-termination thresholds (the sampler's ``early_stop_eps``, what ``bake.early_stop_eps``
writes). Quality and sample counts only, no timing (``bench/realtime.py`` times the rows a user
runs), so it may run beside other work.

    python bench/sharpening.py --bakes plain=bake0/baked.pt entropy=bake1/baked.pt \
        [--early-stop 1e-2] [--size 224] [--views 6]

Writes bench/results/sharpening.json, sharpening.png (samples per pixel against PSNR) and
sharpening_seats.png (each bake's view from the round table's other seats: look at them, a
sharper density must not buy its samples with a face missing from a seat).
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Dict, List

import numpy as np
import torch

RESULTS = Path(__file__).parent / "results"


def _psnr(a: torch.Tensor, b: torch.Tensor) -> float:
    return 10 * math.log10(1.0 / max(torch.mean((a - b) ** 2).item(), 1e-12))


def measure(avatar, views, big_views) -> Dict[str, float]:
    """Held-out PSNR/SSIM at the native size, samples per pixel at ``--size``."""
    from kornia.metrics import ssim

    from framework.core import registry
    from framework.core.config import InferenceConfig

    renderer = avatar.renderer(InferenceConfig())
    psnrs, ssims, spp, fg = [], [], [], []
    for view in views:
        out = renderer.render_view(view.K, view.camera_to_head, view.height, view.width,
                                   renderer.prepare(view.code))
        psnrs.append(_psnr(out["rgb"], view.truth))
        ssims.append(float(ssim(out["rgb"].permute(2, 0, 1)[None].clamp(0, 1),
                                view.truth.permute(2, 0, 1)[None], 11).mean()))
    for view in big_views:
        out = renderer.render_view(view.K, view.camera_to_head, view.height, view.width,
                                   renderer.prepare(view.code))
        spp.append(out["samples_per_ray"].mean().item())
        hit = out["opacity"] > 0.5
        fg.append(out["samples_per_ray"][hit].mean().item() if hit.any() else 0.0)
    occupancy = avatar.graph.occupancy_grid()
    baked = isinstance(avatar.graph.field, registry.get("field", "baked").cls)
    return {"occupied_cells": int(occupancy.occupied.sum()),
            "early_stop_eps": occupancy.early_stop_eps,
            # a trained (unbaked) avatar's row has no tables: its field is the network
            "stored_vertices": avatar.graph.field.stored_vertices if baked else 0,
            "samples_per_pixel": float(np.mean(spp)), "samples_per_hit_ray": float(np.mean(fg)),
            "psnr_held_out": float(np.mean(psnrs)), "ssim_held_out": float(np.mean(ssims)),
            "render_path": renderer.path}


def seat_strip(avatar, size: int) -> torch.Tensor:
    """The round table's other seats (``render.*`` defaults) side by side, ``[size, S*size, 3]``,
    with the first training frame's code: what the other seats of a call would see."""
    from framework.core.config import InferenceConfig, RenderConfig
    from framework.geometry.cameras import table_seats
    from framework.inference.render_outputs import codes_from_dataset
    from framework.rendering.renderer import ViewRequest

    seats = table_seats(RenderConfig(), size)
    renderer = avatar.renderer(InferenceConfig())
    frame = renderer.prepare(avatar.normalise(codes_from_dataset(avatar, [0])[0]))
    views = renderer.render_views([ViewRequest(torch.as_tensor(K, dtype=torch.float32),
                                               torch.as_tensor(c2h, dtype=torch.float32),
                                               size, size) for K, c2h in seats], frame)
    return torch.cat([v["rgb"].clamp(0, 1) for v in views], dim=1)


def write_seat_sheet(strips: Dict[str, torch.Tensor], path: Path) -> None:
    """One labelled row of seat views per bake."""
    import cv2

    rows = []
    for name, strip in strips.items():
        image = np.ascontiguousarray((strip.numpy() * 255 + 0.5).astype(np.uint8))
        label = np.full((18, image.shape[1], 3), 255, np.uint8)
        cv2.putText(label, name, (4, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1,
                    cv2.LINE_AA)
        rows += [label, image]
    cv2.imwrite(str(path), cv2.cvtColor(np.concatenate(rows), cv2.COLOR_RGB2BGR))


def table(rows: Dict[str, Dict]) -> str:
    lines = ["| bake | early stop | occupied cells | samples/pixel | samples/hit ray | "
             "held-out PSNR (dB) | SSIM |", "|---|---|---|---|---|---|---|"]
    for name, r in rows.items():
        lines.append(f"| {name} | {r['early_stop_eps']:g} | {r['occupied_cells']:,} | "
                     f"{r['samples_per_pixel']:.2f} | {r['samples_per_hit_ray']:.1f} | "
                     f"{r['psnr_held_out']:.2f} | {r['ssim_held_out']:.3f} |")
    return "\n".join(lines)


def plot(rows: Dict[str, Dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for name, r in rows.items():
        ax.scatter(r["samples_per_pixel"], r["psnr_held_out"])
        ax.annotate(name, (r["samples_per_pixel"], r["psnr_held_out"]), fontsize=7)
    ax.axvline(6, color="r", linestyle="--", label="6 samples/pixel target")
    ax.set_xlabel("samples per pixel (224^2 held-out views)")
    ax.set_ylabel("held-out PSNR (dB)")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> None:
    from framework.core.io import atomic_path, write_json
    from framework.inference.frame_profile import dataset_views
    from framework.rendering.avatar import load_avatar

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--bakes", nargs="+", required=True, metavar="NAME=PATH")
    parser.add_argument("--early-stop", nargs="*", type=float, default=[],
                        help="also render each bake with these early_stop_eps")
    parser.add_argument("--size", type=int, default=224)
    parser.add_argument("--views", type=int, default=6, help="held-out views (0: all)")
    parser.add_argument("--seat-size", type=int, default=112,
                        help="pixels per seat view in <out>_seats.png (0: none)")
    parser.add_argument("--out", default=str(RESULTS / "sharpening"))
    args = parser.parse_args()

    rows: Dict[str, Dict] = {}
    strips: Dict[str, torch.Tensor] = {}
    dataset_of: List[str] = []
    for spec in args.bakes:
        name, _, path = spec.partition("=")
        avatar = load_avatar(path)
        dataset = avatar.training_dataset()
        dataset_of.append(str(Path(dataset.root).resolve()))
        views = dataset_views(dataset, avatar.normalise, avatar.background, 0, "cpu")
        big = dataset_views(dataset, avatar.normalise, avatar.background, args.size, "cpu")
        if args.views:
            views, big = views[:args.views], big[:args.views]
        rows[name] = {**measure(avatar, views, big), "bake": path}
        if args.seat_size:
            strips[name] = seat_strip(avatar, args.seat_size)
        occupancy = avatar.graph.sampler
        for eps in args.early_stop:
            own = occupancy.early_stop_eps
            occupancy.early_stop_eps = eps
            rows[f"{name}, early stop {eps:g}"] = {**measure(avatar, views, big), "bake": path}
            occupancy.early_stop_eps = own
        print(table({k: v for k, v in rows.items() if k.startswith(name)}), flush=True)
    if len(set(dataset_of)) > 1:
        print(f"warning: the bakes were trained on different datasets: {sorted(set(dataset_of))}")
    print(table(rows))
    out = Path(args.out)
    write_json(out.with_suffix(".json"), {"size": args.size, "views": args.views,
                                          "rows": rows})
    with atomic_path(out.with_suffix(".png")) as tmp:
        plot(rows, tmp, f"bakes of one avatar: samples per pixel vs held-out PSNR")
    if strips:
        with atomic_path(out.with_name(out.name + "_seats.png")) as tmp:
            write_seat_sheet(strips, tmp)
    print(f"wrote {out.with_suffix('.json')} and {out.with_suffix('.png')}"
          + (f" and {out.name}_seats.png (the other seats of each bake)" if strips else ""))


if __name__ == "__main__":
    main()
