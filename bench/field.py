"""Neural-field core, measured side by side in one run (never asserted in tests).

1. Encoders: points/s forward (no grad) and forward+backward (gradients to the input and the
   parameters) for typical sizes: hash 16x2x2^19 vs 2^14 (eager, and compiled unless
   ``--no-compile``), Fourier L = 6 / 10, one-blob, spherical harmonics.
2. Samplers on a synthetic sparse scene (a sharp sphere of radius 0.5 in the box [-1, 1]^3):
   samples per ray and render milliseconds of uniform vs occupancy (with and without early
   termination) at similar step sizes, each image's PSNR against a 1024-sample uniform reference,
   and the time a real field (hash 2^19 + MLPs) takes on the same samples.

    python bench/field.py [--points 131072] [--image 64] [--repeats 5] [--out DIR]

Prints two tables, writes ``field.json`` and ``field.png`` (images and samples per ray).
"""

from __future__ import annotations

import argparse
import math
import platform
from pathlib import Path

import torch

from timing import timed

from framework.core import registry
from framework.core.contracts import Rays
from framework.core.discovery import load_plugins
from framework.core.io import atomic_path, write_json
from framework.rendering.compositing import composite


def least(fn, repeats: int) -> float:
    return timed(fn, repeats)[1]


AABB = torch.tensor([-1.0, -1.0, -1.0, 1.0, 1.0, 1.0])
RADIUS, EDGE = 0.5, 0.005


# --- 1. encoders -------------------------------------------------------------------------
def encoder_cases(compile_hash: bool):
    hash19 = {"name": "hash", "log2_table_size": 19}
    hash14 = {"name": "hash", "log2_table_size": 14}
    cases = [("hash 16x2x2^19", hash19), ("hash 16x2x2^14", hash14)]
    if compile_hash:
        cases.append(("hash 16x2x2^19 compiled", {**hash19, "compile": True}))
    return cases + [("fourier L=6", {"name": "fourier", "num_frequencies": 6}),
                    ("fourier L=10", {"name": "fourier", "num_frequencies": 10}),
                    ("oneblob 16 bins", {"name": "oneblob", "bins": 16}),
                    ("sh degree 4", {"name": "sh", "degree": 4})]


def bench_encoders(n: int, repeats: int, compile_hash: bool):
    rows = []
    x = torch.rand(n, 3)
    for label, cfg in encoder_cases(compile_hash):
        enc = registry.build("encoder", cfg, in_dim=3)

        def forward():
            with torch.no_grad():
                enc(x)

        def forward_backward():
            xg = x.clone().requires_grad_(True)
            enc.zero_grad(set_to_none=True)
            enc(xg).sum().backward()

        t_fwd, t_bwd = least(forward, repeats), least(forward_backward, repeats)
        rows.append({"encoder": label, "out_dim": enc.out_dim,
                     "params": sum(p.numel() for p in enc.parameters()),
                     "fwd_ms": 1e3 * t_fwd, "fwd_bwd_ms": 1e3 * t_bwd,
                     "fwd_Mpts_s": n / t_fwd / 1e6, "fwd_bwd_Mpts_s": n / t_bwd / 1e6})
    return rows


# --- 2. samplers on a sparse scene -------------------------------------------------------
def sphere_density(x):
    return 200.0 * torch.sigmoid((RADIUS - x.norm(dim=-1)) / EDGE)


def sphere_colour(x):
    return 0.5 + 0.5 * torch.sin(torch.stack([6 * x[:, 0], 6 * x[:, 1] + 1, 6 * x[:, 2] + 2], 1))


def camera_rays(size: int) -> Rays:
    u = torch.linspace(-0.4, 0.4, size)
    grid = torch.stack(torch.meshgrid(u, u, indexing="ij"), -1).reshape(-1, 2)
    d = torch.nn.functional.normalize(torch.cat([grid, torch.ones(len(grid), 1)], 1), dim=1)
    o = torch.tensor([0.3, -0.2, -3.0]).expand_as(d).contiguous()
    return Rays(o, d, torch.full((len(d),), 0.1), torch.full((len(d),), 10.0))


def psnr(a, b) -> float:
    from kornia.metrics import psnr as kpsnr

    return float(kpsnr(a.clamp(0, 1), b.clamp(0, 1), 1.0))


def render(sampler, rays, early_stop: bool):
    samples = sampler.sample(rays, training=False,
                             density_fn=sphere_density if early_stop else None)
    out = composite(sphere_density(samples.positions), sphere_colour(samples.positions),
                    samples, 1.0)
    return samples, out["rgb"]


def bench_samplers(size: int, repeats: int, grid_resolution: int, warmup_updates: int):
    rays = camera_rays(size)
    ref_sampler = registry.build("sampler", {"name": "uniform", "num_samples": 1024}, aabb=AABB)
    _, reference = render(ref_sampler, rays, False)
    field = registry.build("field", {"name": "nerf", "dir_encoder": {"name": "sh"}},
                           pos_encoder=registry.build("encoder", {"name": "hash"}, in_dim=3),
                           aabb=AABB, code_dim=0)
    cases = []  # (label, sampler, early termination); a grid is shared by its two modes
    for n in (64, 128, 256):
        uniform = registry.build("sampler", {"name": "uniform", "num_samples": n}, aabb=AABB)
        cases.append((f"uniform N={n}", uniform, False))
    for n in (64, 128, 256):  # the same step as uniform N on the box's axis-parallel chord 2
        occupancy = registry.build("sampler", {
            "name": "occupancy", "resolution": grid_resolution,
            "num_steps": round(n * math.sqrt(3)), "update_every": 1, "warmup_steps": 10 ** 9},
            aabb=AABB)
        torch.manual_seed(n)
        for step in range(warmup_updates):
            occupancy.update(step, sphere_density)
        cases += [(f"occupancy dt=2/{n}", occupancy, False),
                  (f"occupancy dt=2/{n} +early stop", occupancy, True)]
    rows, images, counts = [], {}, {}
    for label, sampler, early in cases:
        samples, image = render(sampler, rays, early)
        t_sample = least(lambda: sampler.sample(rays, training=False,
                                                density_fn=sphere_density if early else None),
                         repeats)
        t_render = least(lambda: render(sampler, rays, early), repeats)
        with torch.no_grad():  # what a real field costs on these samples
            dirs = rays.directions[samples.ray_indices]
            t_field = least(lambda: field(samples.positions, dirs), repeats)
            t_pass, evaluated = 0.0, samples.positions[:0]
            if early:  # early termination first evaluates the density front to back
                seen = []
                sampler.sample(rays, training=False,
                               density_fn=lambda x: seen.append(x) or sphere_density(x))
                evaluated = torch.cat(seen)
                t_pass = least(lambda: field.density(evaluated), repeats)
        per_ray = torch.bincount(samples.ray_indices, minlength=len(rays))
        rows.append({"sampler": label, "samples_per_ray": len(samples) / len(rays),
                     "max_per_ray": int(per_ray.max()), "sample_ms": 1e3 * t_sample,
                     "render_ms": 1e3 * t_render, "field_ms": 1e3 * t_field,
                     "density_pass_ms": 1e3 * t_pass,
                     "density_evals_per_ray": len(evaluated) / len(rays),
                     "render_hash_ms": 1e3 * (t_render + t_field + t_pass),
                     "psnr_db": psnr(image, reference),
                     "occupied_fraction": getattr(sampler, "occupied_fraction", 1.0)})
        images[label], counts[label] = image, per_ray
    return rows, reference, images, counts


def print_table(rows, columns):
    widths = [max(len(c), *(len(fmt(r[c])) for r in rows)) for c in columns]
    def line(cells):
        return "| " + " | ".join(c.ljust(w) for c, w in zip(cells, widths)) + " |"

    print(line(columns))
    print("|" + "|".join("-" * (w + 2) for w in widths) + "|")
    for r in rows:
        print(line([fmt(r[c]) for c in columns]))


def fmt(v):
    if isinstance(v, float):
        return f"{v:.3f}" if abs(v) < 10 else f"{v:.1f}"
    return str(v)


def save_png(path: Path, size: int, reference, images, counts):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = ["uniform N=128", "occupancy dt=2/128", "occupancy dt=2/128 +early stop"]
    fig, axes = plt.subplots(2, 4, figsize=(13, 6.5))
    axes[0, 0].imshow(reference.view(size, size, 3).numpy())
    axes[0, 0].set_title("uniform N=1024 (reference)")
    axes[1, 0].axis("off")
    for i, label in enumerate(labels, start=1):
        axes[0, i].imshow(images[label].view(size, size, 3).clamp(0, 1).numpy())
        axes[0, i].set_title(label, fontsize=9)
        im = axes[1, i].imshow(counts[label].view(size, size).numpy(), cmap="magma")
        axes[1, i].set_title("samples per ray", fontsize=9)
        fig.colorbar(im, ax=axes[1, i], fraction=0.046)
    for ax in axes.flat:
        ax.set_xticks([])
        ax.set_yticks([])
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=90)
    plt.close(fig)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=131072)
    parser.add_argument("--image", type=int, default=64, help="rendered image is image^2 rays")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--grid", type=int, default=64, help="occupancy grid resolution")
    parser.add_argument("--warmup-updates", type=int, default=32)
    parser.add_argument("--no-compile", action="store_true", help="skip the compiled hash row")
    parser.add_argument("--out", type=Path, default=Path("outputs/bench"))
    args = parser.parse_args()
    torch.manual_seed(0)
    load_plugins()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, "
          f"{platform.processor() or platform.machine()}")

    enc_rows = bench_encoders(args.points, args.repeats, not args.no_compile)
    print(f"\nEncoders, {args.points} points (least of {args.repeats}; fwd+bwd: grads to "
          "input and parameters)")
    print_table(enc_rows, ["encoder", "out_dim", "params", "fwd_ms", "fwd_bwd_ms", "fwd_Mpts_s",
                           "fwd_bwd_Mpts_s"])

    smp_rows, reference, images, counts = bench_samplers(args.image, args.repeats, args.grid,
                                                         args.warmup_updates)
    print(f"\nSamplers, sharp sphere (r={RADIUS}) in [-1,1]^3, {args.image}x{args.image} rays, "
          f"occupancy grid {args.grid}^3 after {args.warmup_updates} warm-up updates; "
          "PSNR against uniform N=1024.\nrender = sample + analytic field + composite; "
          "field = nerf field (hash 16x2x2^19 + MLPs) on the final samples; density_pass = its "
          "density on the steps early termination evaluates; render_hash = the three summed")
    print_table(smp_rows, ["sampler", "samples_per_ray", "max_per_ray", "sample_ms", "render_ms",
                           "field_ms", "density_evals_per_ray", "density_pass_ms",
                           "render_hash_ms", "psnr_db",
                           "occupied_fraction"])

    args.out.mkdir(parents=True, exist_ok=True)
    write_json(args.out / "field.json", {
        "torch": torch.__version__, "threads": torch.get_num_threads(), "points": args.points,
        "image": args.image, "repeats": args.repeats, "grid": args.grid,
        "encoders": enc_rows, "samplers": smp_rows})
    save_png(args.out / "field.png", args.image, reference, images, counts)
    print(f"\nwrote {args.out / 'field.json'} and {args.out / 'field.png'}")


if __name__ == "__main__":
    main()
