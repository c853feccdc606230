"""Each Warp kernel (framework/kernels/) against its torch counterpart, same inputs, one run.

1. Hash encoding, forward and forward + backward (gradients into the table and the points):
   the issue's 262,144 points and the main job's batch (``--batch-rays`` x ``--spr`` points),
   conf/encoder/hash.yaml's defaults (8 levels x 2 features, 2^16 table, 16..512), against
   ``HashEncoder`` with ``kernels: torch``.
2. Packed compositor against ``framework.rendering.compositing.composite``: forward + backward at the main
   job's batch, forward at a ``--size``^2 view (``--spr`` samples per ray).
3. Baked-field marcher at ``--size``^2 on a head-sized ellipsoid (a ``--baked-res``^3 sparse
   baked grid of density + ``--features`` features, a 64^3 occupancy grid, the sampler's step
   and early termination), rigid and through a per-frame warp grid, against today's torch path
   (``OccupancySampler.sample`` with early termination + ``BakedField.lookup`` + ``composite``,
   as ``AvatarGraph._deferred``) and against the kernel's own torch reference; the marcher in
   rounds with an analytic field against the sampler + ``composite``.

torch's OpenMP workers spin after each parallel op (libgomp's default wait policy) and compete
with the Warp launches for the 2 cores; ``OMP_WAIT_POLICY`` is recorded: compare a run with
``OMP_WAIT_POLICY=PASSIVE``.

Per case: median (and least) ms over ``--repeats`` (>= 7) calls after a warm-up, speed-up
(torch median / warp median), max abs error of every output (the input gradient relative to
its largest value). ``uptime`` before and after goes into the output: quote numbers only from
a quiet machine (load <= 1.0, see DEVELOPERS.md).

    python bench/kernels.py [--repeats 7] [--threads 2] [--size 224] [--out bench/results/kernels]

Prints a table, writes ``<out>.json`` and ``<out>.png``.
"""

from __future__ import annotations

import argparse
import math
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable, Dict, List

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's framework

from timing import timed  # noqa: E402

from framework.core import registry
from framework.rendering import compositing as render  # noqa: E402
from framework.core.contracts import Deformer, Rays, Samples  # noqa: E402
from framework.core.discovery import load_plugins  # noqa: E402
from framework.core.io import atomic_path, write_json  # noqa: E402

RESULTS = Path(__file__).parent / "results"
AABB = torch.tensor([-1.0, -1.0, -1.0, 1.0, 1.0, 1.0])
RADII = torch.tensor([0.55, 0.7, 0.6])  # the yardstick's head (../shared/bench)


def uptime() -> str:
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    except OSError:
        return "load average: %.2f, %.2f, %.2f" % os.getloadavg()


def max_err(a, b) -> float:
    return max(float((x.double() - y.double()).abs().max()) if x.numel() else 0.0
               for x, y in zip(a, b))


def case(name: str, torch_fn: Callable, warp_fn: Callable, compare: Callable,
         repeats: int, **extra) -> Dict:
    """Time both on the same inputs and compare their outputs."""
    error = compare(torch_fn(), warp_fn())
    t_med, t_min = timed(torch_fn, repeats)
    w_med, w_min = timed(warp_fn, repeats)
    row = {"case": name, "torch_ms": 1e3 * t_med, "torch_ms_least": 1e3 * t_min,
           "warp_ms": 1e3 * w_med, "warp_ms_least": 1e3 * w_min, "speedup": t_med / w_med,
           "max_abs_error": error, **extra}
    print(f"  {name:<44} torch {row['torch_ms']:9.1f} ms  warp {row['warp_ms']:8.1f} ms  "
          f"x{row['speedup']:6.1f}  err {error:.1e}", flush=True)
    return row


# --- 1. hash encoding ----------------------------------------------------------------------
def hash_cases(points: List[int], repeats: int) -> List[Dict]:
    torch.manual_seed(0)
    ref = registry.build("encoder", {"name": "hash", "kernels": "torch"}, in_dim=3)
    torch.nn.init.normal_(ref.embeddings, std=1e-2)
    fast = registry.build("encoder", {"name": "hash", "kernels": "warp"}, in_dim=3)
    fast.load_state_dict(ref.state_dict())
    rows = []
    for n in points:
        x = torch.rand(n, 3)
        g = torch.randn(n, ref.out_dim)

        def forward(enc):
            with torch.no_grad():
                return [enc(x)]

        def both(enc):
            xg = x.clone().requires_grad_(True)
            y = enc(xg)
            gx, gt = torch.autograd.grad(y, [xg, enc.embeddings], g)
            return [y.detach(), gt, gx / gx.abs().max()]
        label = f"hash {ref.cfg.num_levels}x{ref.cfg.features_per_level}x2^" \
                f"{ref.cfg.log2_table_size}, {n:,} pts"
        rows.append(case(f"{label}: forward", lambda: forward(ref), lambda: forward(fast),
                         max_err, repeats, kernel="hash", points=n))
        rows.append(case(f"{label}: fwd+bwd", lambda: both(ref), lambda: both(fast), max_err,
                         repeats, kernel="hash", points=n))
    return rows


# --- 2. compositor ---------------------------------------------------------------------------
def pack(n_rays: int, spr: int, seed: int = 0):
    """Packed samples: ``0 .. 2 spr`` per ray at a fixed step, sigma in [0, 50)."""
    g = torch.Generator().manual_seed(seed)
    counts = torch.randint(0, 2 * spr + 1, (n_rays,), generator=g)
    rays = torch.repeat_interleave(torch.arange(n_rays), counts)
    rank = torch.arange(len(rays)) - torch.repeat_interleave(torch.cumsum(counts, 0) - counts,
                                                             counts)
    t0 = 1.5 + rank * 0.0135
    return (torch.rand(len(rays), generator=g) * 50, torch.rand(len(rays), 3, generator=g),
            t0, t0 + 0.0135, rays, n_rays)


def composite_cases(batch_rays: int, view_rays: int, spr: int, repeats: int) -> List[Dict]:
    from framework.kernels.composite_warp import composite_warp

    def ref(sigma, rgb, t0, t1, rays, n):
        s = Samples(positions=t0.new_zeros(len(t0), 3), t_starts=t0, t_ends=t1,
                    ray_indices=rays, n_rays=n)
        return render.composite(sigma, rgb, s, 0.5)

    def fast(sigma, rgb, t0, t1, rays, n):
        return composite_warp(sigma, rgb, t0, t1, rays, n, 0.5)

    keys = ("rgb", "opacity", "depth", "weights")
    train = pack(batch_rays, spr)

    def train_step(fn):
        sigma, rgb = (t.clone().requires_grad_(True) for t in train[:2])
        out = fn(sigma, rgb, *train[2:])
        loss = ((out["rgb"] - 0.3) ** 2).sum() + out["depth"].sum() * 1e-2 + \
            out["opacity"].sum()
        return [out[k].detach() for k in keys] + list(torch.autograd.grad(loss, [sigma, rgb]))

    view = pack(view_rays, spr, 1)

    def view_forward(fn):
        with torch.no_grad():
            out = fn(*view)
        return [out[k] for k in keys]
    m_train, m_view = len(train[0]), len(view[0])
    return [case(f"composite fwd+bwd, {batch_rays} rays, M={m_train:,}",
                 lambda: train_step(ref), lambda: train_step(fast), max_err, repeats,
                 kernel="composite", rays=batch_rays, samples=m_train),
            case(f"composite forward, {view_rays:,} rays, M={m_view:,}",
                 lambda: view_forward(ref), lambda: view_forward(fast), max_err, repeats,
                 kernel="composite", rays=view_rays, samples=m_view)]


# --- 3. baked-field marcher ------------------------------------------------------------------
class Twist(Deformer):
    """A smooth observed -> canonical warp standing in for a prepared dq_grid."""

    def forward(self, x, code):
        a = 0.2 * x[:, 1]
        c, s = torch.cos(a), torch.sin(a)
        return torch.stack([c * x[:, 0] - s * x[:, 2], x[:, 1], s * x[:, 0] + c * x[:, 2]], 1), {}


def head_scene(baked_res: int, features: int):
    """The yardstick's ellipsoid (sigma 400 inside, a soft edge of 1/20 of the radius), stored
    sparsely like a bake: vertices of the cells that reach inside, raw density log(sigma)
    (EMPTY_DENSITY where it is 0), smooth features; a 64^3 occupancy grid of its cells."""
    from framework.geometry import grid
    from plugins.fields.baked import EMPTY_DENSITY

    sampler = registry.build("sampler", {"name": "occupancy", "resolution": 64}, aabb=AABB)
    pts = sampler.cell_points(torch.arange(64 ** 3))
    half = (AABB[3:] - AABB[:3]) / 128  # a cell is occupied if it reaches inside the head
    sampler.set_occupied(((pts.abs() - half).clamp(min=0) / RADII).norm(dim=1) < 1.0)
    field = registry.build("field", {"name": "baked", "resolution": baked_res,
                                     "feature_dim": features, "dir_encoder": None,
                                     "code_encoder": None, "color_code": False},
                           aabb=AABB, code_dim=0)
    cells = torch.arange(baked_res ** 3)
    ijk = torch.stack([cells // baked_res ** 2, (cells // baked_res) % baked_res,
                       cells % baked_res], 1)
    centre = AABB[:3] + (ijk + 0.5) * (AABB[3:] - AABB[:3]) / baked_res
    vertices = grid.cell_vertices(cells[(centre / RADII).norm(dim=1) < 1.05], baked_res)
    x = grid.vertex_points(vertices, AABB, baked_res)
    r = (x / RADII).norm(dim=1)
    sigma = 400.0 * ((1.0 - r) * 20).clamp(0, 1)
    raw = torch.where(sigma > 0, sigma.clamp(min=1e-30).log(), torch.full_like(r, EMPTY_DENSITY))
    feats = torch.stack([torch.sin(3 * x[:, 0] + i) * torch.cos(2 * x[:, 1] - i)
                         for i in range(features)], 1)
    field.set_tables(vertices, raw, feats)
    return sampler, field


def view_rays(size: int) -> Rays:
    """The yardstick's camera: 2.5 in front of the head, focal 1.2 x size."""
    u, v = torch.meshgrid(torch.arange(size) + 0.5, torch.arange(size) + 0.5, indexing="xy")
    d = torch.stack([(u - size / 2) / (1.2 * size), (v - size / 2) / (1.2 * size),
                     torch.ones_like(u)], -1).reshape(-1, 3)
    d = d / d.norm(dim=1, keepdim=True)
    o = torch.tensor([0.0, 0.0, -2.5]).expand_as(d).contiguous()
    return Rays(o, d, torch.zeros(len(d)), torch.full((len(d),), math.inf))


def march_cases(size: int, baked_res: int, features: int, repeats: int) -> List[Dict]:
    from framework.kernels.march import BAKED_MARCHERS, march_rounds
    from framework.geometry.warp_lattice import WarpLattice

    sampler, field = head_scene(baked_res, features)
    rays = view_rays(size)
    warp = WarpLattice.of(sampler).sample(lambda x: Twist()(x, None)[0])

    def product(with_warp: bool):
        """Today's torch path for the same view (the graph's deferred branch)."""
        def canonical(x):
            return warp.apply(x) if with_warp else x
        with torch.no_grad():
            samples = sampler.sample(rays, training=False,
                                     density_fn=lambda x: field.density(canonical(x)))
            sigma, feats = field.lookup(canonical(samples.positions))
            out = render.composite(sigma, feats.new_zeros(len(sigma), 3), samples, 0.0)
            acc = feats.new_zeros(len(rays), features).index_add_(
                0, samples.ray_indices, out["weights"][:, None] * feats)
        n = torch.bincount(samples.ray_indices, minlength=len(rays))
        return [acc, out["opacity"], out["depth"] * out["opacity"], n]

    def fused(with_warp: bool, backend: str = "warp"):
        r = BAKED_MARCHERS[backend](rays, sampler, field.sparse_grid(),
                                    warp if with_warp else None)
        return [r.features, r.opacity, r.depth * r.opacity, r.samples]

    def compare(a, b):  # features, opacity, depth x opacity (depth of a transparent ray is noise)
        return max_err(a[:3], b[:3])
    _, opacity, _, n = fused(False)
    info = dict(kernel="march", rays=len(rays), baked_res=baked_res, features=features,
                stored_vertices=field.stored_vertices, samples_per_ray=float(n.float().mean()),
                samples_per_foreground_ray=float(n[opacity > 1e-3].float().mean()))
    rows = []
    for with_warp in (False, True):
        label = f"march {size}^2, {baked_res}^3 baked" + (" + warp grid" if with_warp else "")
        rows.append(case(f"{label} vs sampler", lambda: product(with_warp),
                         lambda: fused(with_warp), compare, repeats, **info,
                         warp_grid=with_warp, baseline="OccupancySampler + composite"))
    rows.append(case(f"march {size}^2 vs its torch reference",
                     lambda: fused(False, "torch"), lambda: fused(False), compare, repeats,
                     **info, warp_grid=False, baseline="march_baked_torch"))

    def sigma_of(x):  # an analytic field: the marcher's own cost, not a network's
        return 400.0 * ((1.0 - (x / RADII).norm(dim=1)) * 20).clamp(0, 1)

    def colour(x, dirs):
        return torch.sigmoid(3 * x + dirs)

    def sampled():
        """The torch path for a field evaluated per sample (field=nerf at inference)."""
        with torch.no_grad():
            samples = sampler.sample(rays, training=False, density_fn=sigma_of)
            out = render.composite(sigma_of(samples.positions),
                                   colour(samples.positions, rays.directions[samples.ray_indices]),
                                   samples, 0.0)
        return [out["rgb"], out["opacity"], out["depth"] * out["opacity"]]

    def in_rounds():
        r = march_rounds(rays, sampler,
                         lambda x, ids: (sigma_of(x), colour(x, rays.directions[ids])), 3)
        return [r.features, r.opacity, r.depth * r.opacity]
    rows.append(case(f"march in rounds {size}^2, analytic field vs sampler", sampled,
                     in_rounds, max_err, repeats, kernel="march_rounds", rays=len(rays),
                     baseline="OccupancySampler + composite"))
    return rows


def plot(rows: List[Dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    names = [r["case"] for r in rows]
    y = np.arange(len(rows))
    fig, ax = plt.subplots(figsize=(11, 0.45 * len(rows) + 1.5))
    ax.barh(y + 0.2, [r["torch_ms"] for r in rows], 0.4, label="torch")
    ax.barh(y - 0.2, [r["warp_ms"] for r in rows], 0.4, label="warp")
    for i, r in enumerate(rows):
        ax.text(r["torch_ms"], i + 0.2, f" x{r['speedup']:.1f}", va="center", fontsize=7)
    ax.set_yticks(y, names, fontsize=7)
    ax.invert_yaxis()
    ax.set_xscale("log")
    ax.set_xlabel("ms (median)")
    ax.set_title(title, fontsize=8)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--points", type=int, default=262144)
    p.add_argument("--batch-rays", type=int, default=1024, help="the main job's train.batch_rays")
    p.add_argument("--spr", type=int, default=19, help="samples per ray (main job: ~18.6)")
    p.add_argument("--size", type=int, default=224)
    p.add_argument("--baked-res", type=int, default=128)
    p.add_argument("--features", type=int, default=8)
    p.add_argument("--out", default=str(RESULTS / "kernels"))
    args = p.parse_args()
    if args.repeats < 7:
        p.error("--repeats must be >= 7 (medians of fewer runs are noise on this machine)")
    torch.set_num_threads(args.threads)
    load_plugins()
    import warp

    before = uptime()
    print(f"uptime before: {before}", flush=True)
    rows = hash_cases([args.points, args.batch_rays * args.spr], args.repeats)
    rows += composite_cases(args.batch_rays, args.size ** 2, args.spr, args.repeats)
    rows += march_cases(args.size, args.baked_res, args.features, args.repeats)
    after = uptime()
    print(f"uptime after: {after}")
    info = {"machine": f"{os.cpu_count()} CPU cores, torch {torch.__version__}, "
                       f"warp {warp.__version__}, {args.threads} threads",
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            "uptime_before": before, "uptime_after": after,
            "load_average_after": os.getloadavg(), "repeats": args.repeats,
            "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", "(unset)"),
            "args": vars(args)}
    out = Path(args.out)
    write_json(out.with_suffix(".json"), {"info": info, "cases": rows})
    with atomic_path(out.with_suffix(".png")) as tmp:
        plot(rows, tmp, f"{info['machine']}; {info['date']}; "
                        f"load average after {info['load_average_after'][0]:.2f}")
    print(f"wrote {out.with_suffix('.json')} and {out.with_suffix('.png')}")


if __name__ == "__main__":
    main()
