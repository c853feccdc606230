"""Deformer cost side by side: none / offset / dq_grid (several lattices), per sample count.

Times, per configuration and sample count (best of ``--repeats`` after one warm-up):

* ``fwd``: ``forward(x, code)`` without gradients, one expression code for all points;
* ``fwd+bwd``: the same with gradients, plus the backward pass of ``out.sum()`` (training);
* ``live``: the inference path, ``frame_state(code)`` then ``warp_with_state(x, state)`` under
  no_grad (for dq_grid the node network runs once per frame; the state is included).

Points are uniform in an ellipsoid filling the head box (a stand-in for occupied space), and
dq_grid's nodes are activated from points of that ellipsoid, as the occupancy grid would.

    python bench/deformers.py                      # 100k and 1M samples
    python bench/deformers.py --sizes 20000 --repeats 2   # a quick look
    python bench/deformers.py --threads 1                 # steadier on a busy machine

Writes ``bench/results/deformers.json`` and ``bench/results/deformers.png``.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

import torch

from framework.core.discovery import load_plugins
from framework.core.io import atomic_path, write_json
from framework.core.registry import build

AABB = torch.tensor([-0.12, -0.16, -0.14, 0.12, 0.14, 0.14])  # a head box in metres
RESULTS = Path(__file__).parent / "results"


def configs():
    """(label, deformer config) pairs, cheapest first."""
    fourier = {"name": "fourier"}
    identity = {"name": "identity"}
    dq = {"name": "dq_grid", "pos_encoder": fourier, "code_encoder": identity}
    return [
        ("none", {"name": "none"}),
        ("offset 3x128", {"name": "offset", "pos_encoder": fourier, "code_encoder": identity}),
        ("dq_grid r8 k8", {**dq, "resolution": 8}),
        ("dq_grid r16 k8", {**dq, "resolution": 16}),
        ("dq_grid r16 k4", {**dq, "resolution": 16, "k": 4}),
        ("dq_grid r16 k8 nb3", {**dq, "resolution": 16, "neighbourhood": 3}),
        ("dq_grid r32 k8", {**dq, "resolution": 32}),
    ]


def ellipsoid_points(n: int, generator: torch.Generator) -> torch.Tensor:
    """Uniform points inside the ellipsoid inscribed in the head box."""
    centre, half = (AABB[:3] + AABB[3:]) / 2, (AABB[3:] - AABB[:3]) / 2
    out = []
    while sum(len(o) for o in out) < n:
        u = torch.rand(2 * n, 3, generator=generator) * 2 - 1
        out.append(u[u.square().sum(1) <= 1])
    return centre + torch.cat(out)[:n] * half


def best_ms(fn, repeats: int) -> float:
    """Fastest of ``repeats`` runs after a warm-up: on a machine shared with other jobs the
    minimum estimates the cost itself, the median mostly measures the neighbours."""
    fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append((time.perf_counter() - start) * 1e3)
    return min(times)


def measure(deformer, x: torch.Tensor, code: torch.Tensor, repeats: int, sync) -> dict:
    """Best-of-``repeats`` ms of the three paths; ``sync`` waits for the device (CUDA) before the clock."""
    codes = code.expand(len(x), -1)

    def forward():
        with torch.no_grad():
            deformer(x, codes)
        sync()

    def forward_backward():
        deformer.zero_grad(set_to_none=True)
        out, aux = deformer(x, codes)
        loss = out.sum() + sum(aux.values())
        if loss.requires_grad:
            loss.backward()
        sync()

    def live():
        with torch.no_grad():
            state = None if deformer.rigid else deformer.frame_state(code)
            if state is None:
                deformer(x, codes)
            else:
                deformer.warp_with_state(x, state)
        sync()

    return {"fwd_ms": best_ms(forward, repeats),
            "fwd_bwd_ms": best_ms(forward_backward, repeats),
            "live_ms": best_ms(live, repeats)}


def plot(rows, sizes, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = list(dict.fromkeys(r["config"] for r in rows))
    fig, axes = plt.subplots(1, len(sizes), figsize=(6 * len(sizes), 4), squeeze=False)
    for ax, n in zip(axes[0], sizes):
        sub = {r["config"]: r for r in rows if r["samples"] == n}
        pos = torch.arange(len(labels)).tolist()
        for j, (key, name) in enumerate((("fwd_ms", "fwd"), ("fwd_bwd_ms", "fwd+bwd"),
                                         ("live_ms", "live"))):
            ax.bar([p + (j - 1) * 0.27 for p in pos],
                   [max(sub[c][key], 1e-3) for c in labels], width=0.27, label=name)
        ax.set_yscale("log")
        ax.set_xticks(pos, labels, rotation=35, ha="right", fontsize=8)
        ax.set_ylabel("ms")
        ax.set_title(f"{n:,} samples")
        ax.legend(fontsize=8)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[100_000, 1_000_000])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--code-dim", type=int, default=32)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=0,
                        help="torch CPU threads (0: torch's default); 1 is steadier on a busy "
                             "machine")
    parser.add_argument("--out", type=Path, default=RESULTS / "deformers.json")
    args = parser.parse_args()

    if args.threads:
        torch.set_num_threads(args.threads)
    load_plugins()
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    device = torch.device(args.device)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    code = torch.randn(args.code_dim, generator=gen).to(device)
    activation = ellipsoid_points(20_000, gen).to(device)
    data = {n: ellipsoid_points(n, gen).to(device) for n in args.sizes}

    rows, load_start = [], os.getloadavg()[0]
    header = f"{'config':20s} {'nodes':>6s} {'samples':>9s} {'fwd ms':>9s} {'fwd+bwd ms':>11s} " \
             f"{'live ms':>9s}"
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {device}, "
          f"code_dim {args.code_dim}, best of {args.repeats}, load average "
          f"{load_start:.1f}\n{header}\n{'-' * len(header)}")
    for label, cfg in configs():
        deformer = build("deformer", cfg, aabb=AABB.to(device), code_dim=args.code_dim)
        deformer = deformer.to(device)
        nodes = 0
        if hasattr(deformer, "set_active_nodes"):
            deformer.set_active_nodes(activation)
            nodes = deformer.num_active_nodes
        for n in args.sizes:
            result = measure(deformer, data[n], code, args.repeats, sync)
            rows.append({"config": label, "deformer": cfg, "active_nodes": nodes, "samples": n,
                         **result})
            print(f"{label:20s} {nodes:6d} {n:9,d} {result['fwd_ms']:9.1f} "
                  f"{result['fwd_bwd_ms']:11.1f} {result['live_ms']:9.1f}", flush=True)

    write_json(args.out, {
        "torch": torch.__version__, "threads": torch.get_num_threads(), "device": str(device),
        "machine": platform.processor() or platform.machine(), "code_dim": args.code_dim,
        "repeats": args.repeats, "statistic": "min",
        "load_average_1min_start_end": [load_start, os.getloadavg()[0]],
        "aabb": AABB.tolist(), "rows": rows})
    plot(rows, args.sizes, args.out.with_suffix(".png"))
    print(f"wrote {args.out} and {args.out.with_suffix('.png')}")


if __name__ == "__main__":
    main()
