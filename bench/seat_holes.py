"""Holes at the seats: each bake's seat views against the unbaked avatar's, seat by seat.

A bake is a copy of a trained avatar for real time; from the round table's other seats
(``render.*`` defaults: 6 seats, 0.6 m, at ±60°, ±30° and straight across) it must show the face
the trained avatar shows there. For each seat and each of ``--frames`` training codes (evenly
spaced over the clip) both are rendered at ``--size`` through the product's renderer (default
``inference.*``, as ``task=render`` draws a seat); per seat: the PSNR of the bake's view against
the unbaked one, the bake's mean opacity where the unbaked view is opaque (> 0.5), the share of
those pixels the bake leaves see-through (opacity < 0.5: a hole), and the samples per pixel the
bake marches. The held-out rows (samples per pixel at ``--size``, PSNR against the photographs)
are bench/sharpening.py's. Quality and sample counts only, no timing, so it may run beside
other work.

    python bench/seat_holes.py --teacher run/train/checkpoint.pt \
        --bakes before=old/baked.pt after=new/baked.pt --out <outputs>/seat_holes_clip

Writes ``<out>.json``, ``<out>.md`` (the table) and ``<out>.png`` (per row: the unbaked seats,
then each bake's).
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Dict, List

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]


def seat_views(avatar, codes: List[torch.Tensor], size: int) -> List[List[dict]]:
    """Per code, every seat's render (``rgb``, ``opacity``, ``samples_per_ray``)."""
    from framework.core.config import InferenceConfig, RenderConfig
    from framework.geometry.cameras import table_seats
    from framework.rendering.renderer import ViewRequest

    renderer = avatar.renderer(InferenceConfig())
    seats = [ViewRequest(torch.as_tensor(K, dtype=torch.float32),
                         torch.as_tensor(c2h, dtype=torch.float32), size, size)
             for K, c2h in table_seats(RenderConfig(), size)]
    with torch.no_grad():
        return [renderer.render_views(seats, renderer.prepare(code)) for code in codes]


def compare(teacher: List[List[dict]], bake: List[List[dict]]) -> List[Dict[str, float]]:
    """Per seat, over the codes: PSNR against the teacher, opacity and hole share where the
    teacher is opaque, samples per pixel."""
    rows = []
    for s in range(len(teacher[0])):
        mse, opacity, holes, spp = [], [], [], []
        for t_views, b_views in zip(teacher, bake):
            t, b = t_views[s], b_views[s]
            mse.append(torch.mean((t["rgb"].clamp(0, 1) - b["rgb"].clamp(0, 1)) ** 2).item())
            face = t["opacity"] > 0.5
            opacity.append(b["opacity"][face].mean().item())
            holes.append((b["opacity"][face] < 0.5).float().mean().item())
            spp.append(b["samples_per_ray"].float().mean().item())
        rows.append({"seat": s + 1, "psnr_vs_unbaked": 10 * math.log10(1 / max(np.mean(mse),
                                                                                 1e-12)),
                     "opacity_on_face": float(np.mean(opacity)),
                     "hole_share": float(np.mean(holes)),
                     "samples_per_pixel": float(np.mean(spp))})
    return rows


def strips(renders: Dict[str, List[List[dict]]]) -> Dict[str, torch.Tensor]:
    """Per avatar, its seats (first code) side by side: what bench/sharpening.py's sheet takes."""
    return {name: torch.cat([v["rgb"].clamp(0, 1) for v in views[0]], dim=1)
            for name, views in renders.items()}


def table(results: Dict[str, dict]) -> str:
    lines = ["| bake | seat | PSNR vs unbaked (dB) | opacity on the face | holes | "
             "samples/pixel (seat) |", "|---|---|---|---|---|---|"]
    for name, r in results.items():
        for s in r["seats"]:
            lines.append(f"| {name} | {s['seat']} | {s['psnr_vs_unbaked']:.2f} | "
                         f"{s['opacity_on_face']:.3f} | {100 * s['hole_share']:.2f}% | "
                         f"{s['samples_per_pixel']:.2f} |")
        h = r["held_out"]
        lines.append(f"| {name} | held out | {h['psnr_held_out']:.2f} (vs photo) | | | "
                     f"{h['samples_per_pixel']:.2f} (all), {h['samples_per_hit_ray']:.1f} "
                     "(hit rays) |")
    return "\n".join(lines)


def main() -> None:
    import sys

    sys.path.insert(0, str(REPO))
    from bench.sharpening import measure, write_seat_sheet
    from framework.core.io import atomic_path, write_json, write_text
    from framework.inference.frame_profile import dataset_views
    from framework.rendering.avatar import load_avatar
    from framework.training.bake import evenly_spaced

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--teacher", required=True, help="the unbaked (trained) checkpoint")
    parser.add_argument("--bakes", nargs="+", required=True, metavar="NAME=PATH")
    parser.add_argument("--size", type=int, default=224)
    parser.add_argument("--frames", type=int, default=2, help="training codes per seat")
    parser.add_argument("--views", type=int, default=6, help="held-out views")
    parser.add_argument("--out", required=True, help="path stem of the outputs")
    args = parser.parse_args()

    teacher = load_avatar(args.teacher)
    dataset = teacher.training_dataset()
    expressions = dataset.tensors("train")["expressions"]
    codes = [teacher.normalise(expressions[i])
             for i in evenly_spaced(len(expressions), args.frames)]
    views = dataset_views(dataset, teacher.normalise, teacher.background, 0, "cpu")
    big = dataset_views(dataset, teacher.normalise, teacher.background, args.size, "cpu")
    views, big = views[:args.views], big[:args.views]
    print("unbaked seats ...", flush=True)
    renders = {"unbaked": seat_views(teacher, codes, args.size)}
    results = {}
    for spec in args.bakes:
        name, _, path = spec.partition("=")
        print(f"{name} ...", flush=True)
        bake = load_avatar(path)
        renders[name] = seat_views(bake, codes, args.size)
        results[name] = {"bake": path, "seats": compare(renders["unbaked"], renders[name]),
                         "held_out": measure(bake, views, big),
                         "occupied_cells": int(bake.graph.occupancy_grid().occupied.sum())}
    text = table(results)
    print(text)
    out = Path(args.out)
    write_json(out.with_suffix(".json"), {"teacher": args.teacher, "size": args.size,
                                          "frames": args.frames, "results": results})
    write_text(out.with_suffix(".md"), text + "\n")
    with atomic_path(out.with_suffix(".png")) as tmp:
        write_seat_sheet(strips(renders), tmp)
    print(f"wrote {out.with_suffix('.json')}, .md and .png")


if __name__ == "__main__":
    main()
