"""Where a frame's time goes, by the categories of the thesis' Table 4.1.

Renders ``bench.frames`` views with ``PROFILER`` on and reports, per category (``model.encoding``,
``model.deformation``, ``model.canonical``, ``render.raymarching``, ``render.composite``,
``render.other``, and ``pose`` with ``bench.pose=true``), the milliseconds per frame (mean ± std
over frames) and the share of the frame, plus samples per ray and rays per second. The graph is a
checkpoint's (``avatar``) or, without one, an untrained graph built from the config, so
a sweep over components can time them without training: its occupancy grid is then carved from
the dataset's masks (the head's visual hull, see ``framework/geometry/carving.py``), or left all occupied
(the worst case) when there is no dataset.

Timer overhead, measured every run (``bench.overhead_rounds``), two ways:

* A/B: the views rendered with the profiler off (how every task runs: hooks in place, each a
  flag check), off with the hooks removed (``PROFILER.bare()``) and on, in rotating order over
  ``bench.overhead_rounds`` rounds, medians compared. Honest but noisy on a shared CPU: frame
  times there vary by several percent between rounds, more than the effect.
* Bound: the disabled cost of one timed call (a hooked forward or a section), measured on a
  no-op module over many calls, times the timed calls per frame, over the frame time. Precise,
  and the number that shows the < 2 % budget is kept.

``task=bench`` is the adapter; a ``-m`` sweep of bench jobs is compared side by side (one
column per configuration) by ``task=report sweep_dir=<multirun dir>`` with :func:`format_table`.
"""

from __future__ import annotations

import math
import statistics
import time
from contextlib import nullcontext
from dataclasses import dataclass
from typing import Callable, Dict, List, Mapping, Optional

import numpy as np
import torch

from framework.core.config import BenchConfig, inference_options
from framework.core.errors import ConfigError, InputError, RoundtableError
from framework.core.profiling import CATEGORIES, PROFILER, Profiler
from framework.rendering.renderer import Renderer


@dataclass
class View:
    """One benchmark view: camera, normalised code, and (at the dataset's size) the truth."""

    K: torch.Tensor  # [3, 3]
    camera_to_head: torch.Tensor  # [4, 4]
    code: Optional[torch.Tensor]  # [C] normalised
    height: int
    width: int
    truth: Optional[torch.Tensor] = None  # [H, W, 3] on the background
    landmarks: Optional[np.ndarray] = None  # [L, 2] for the live pose estimator


@dataclass
class Setup:
    renderer: Renderer
    views: List[View]
    normalise: Callable[[torch.Tensor], torch.Tensor]
    estimator: object = None
    description: str = ""


# --------------------------------------------------------------------------------- set-up

def prepare(cfg, opts: BenchConfig, device: str) -> Setup:
    """The graph and the views to render, from a checkpoint or from the config."""
    from framework.data.dataset import Dataset

    if cfg.avatar:
        from framework.inference.loading import load_for_inference

        avatar, renderer = load_for_inference(cfg.avatar, cfg)
        graph, background, normalise = avatar.graph, avatar.background, avatar.normalise
        dataset = Dataset.load(opts.dataset) if opts.dataset else None
        if dataset is None:
            try:
                dataset = avatar.training_dataset()
            except RoundtableError as err:
                print(f"bench: {err}; rendering round-table seats")
        what = f"checkpoint {cfg.avatar} (step {avatar.step})"
    else:
        from framework.rendering.graph import AvatarGraph

        dataset = Dataset.load(opts.dataset) if opts.dataset else None
        aabb = dataset.scene_aabb if dataset is not None else synthetic_box(cfg)
        code_dim = dataset.expression_dim if dataset is not None else opts.code_dim
        graph = AvatarGraph(cfg, torch.as_tensor(aabb, dtype=torch.float32), code_dim)
        graph.to(device).eval()
        background = torch.tensor(cfg.train.background, dtype=torch.float32, device=device)
        if dataset is not None:
            mean = torch.as_tensor(dataset.expression_mean, device=device)
            std = torch.as_tensor(dataset.expression_std, device=device)
            normalise = lambda c: (c.to(mean) - mean) / std  # noqa: E731
            carve_occupancy(graph, dataset)
            what = f"untrained graph, occupancy carved from {dataset.root}"
        else:
            normalise = lambda c: c  # noqa: E731
            what = "untrained graph, no dataset (occupancy grid all occupied: worst case)"
        renderer = Renderer(graph, background, inference_options(cfg))
    views = (dataset_views(dataset, normalise, background, opts.size, device)
             if dataset is not None else seat_views(cfg.render, graph.code_dim,
                                                 opts.size or cfg.render.size, device))
    estimator = None
    if opts.pose:
        estimator = _pose_estimator(cfg.stream.pose, dataset)
    return Setup(renderer, views, normalise, estimator,
                 f"{what}; {len(views)} distinct views of {views[0].height}x{views[0].width}; "
                 f"renderer {renderer.active}; {renderer.path_report()}")


def synthetic_box(cfg) -> np.ndarray:
    """The scene box of ``data=synthetic``'s head (the box its datasets get): an untrained
    graph without a dataset has no other."""
    from framework.data.schema import resolve_data_config
    from framework.data.synthetic import SyntheticConfig
    from framework.data.synthetic_head import SyntheticHead

    data = resolve_data_config(cfg.data) if cfg.get("data") is not None else None
    if not isinstance(data, SyntheticConfig):
        raise ConfigError("task=bench without avatar or bench.dataset times an untrained graph "
                          "in the synthetic head's box: give data=synthetic or bench.dataset="
                          "<dataset dir>")
    return SyntheticHead(data.seed).scene_aabb()


def carve_occupancy(graph, dataset) -> None:
    """Give an untrained graph's occupancy grid (if its sampler has one) the head's visual hull
    from the dataset's masks, and put a node-lattice deformer's nodes there, as training would."""
    from framework.geometry.carving import carve

    occupancy = graph.occupancy_grid()
    if occupancy is None:
        return
    occupied = carve(dataset, occupancy.res).reshape(-1)
    occupancy.set_occupied(occupied)
    if occupied.any():
        graph.deformer.on_grid_update(occupancy)


def dataset_views(dataset, normalise, background, size: int, device) -> List[View]:
    """The held-out frames (all frames if none are held out), at ``size`` or the native size."""
    split = "val" if len(dataset.ids("val")) else None
    data = dataset.tensors(split, device=device)
    landmarks = dataset.landmarks(split)
    H, W = dataset.image_size
    h, w = (size, size) if size else (H, W)
    scale = torch.tensor([w / W, h / H, 1.0], device=device)[:, None]
    views = []
    for i in range(len(data["images"])):
        truth = None
        if (h, w) == (H, W):
            mask = data["masks"][i][..., None]
            truth = data["images"][i] * mask + background * (1 - mask)
        views.append(View(data["intrinsics"][i] * scale, data["cameras"][i],
                          normalise(data["expressions"][i]), h, w, truth,
                          landmarks[i] * np.array([w / W, h / H])))
    return views


def seat_views(render_opts, code_dim: int, size: int, device) -> List[View]:
    """The other seats of ``render.*``'s table, neutral (mean) expression."""
    from framework.geometry.cameras import table_seats

    code = torch.zeros(code_dim, device=device) if code_dim else None
    return [View(torch.as_tensor(K, dtype=torch.float32, device=device),
                 torch.as_tensor(c2h, dtype=torch.float32, device=device), code, size, size)
            for K, c2h in table_seats(render_opts, size)]


def _pose_estimator(name: str, dataset):
    from framework.core import registry

    if dataset is None or dataset.face_model_path is None:
        raise InputError("bench.pose=true needs a dataset with a face model (bench.dataset=...)")
    return registry.build("pose", {"name": name}, where="stream.pose",
                          face_model=str(dataset.face_model_path))


# -------------------------------------------------------------------------------- timing

def render_bench_view(setup: Setup, view: View) -> Dict[str, torch.Tensor]:
    code = view.code
    if setup.estimator is not None:
        with PROFILER.section("pose"):
            obs = setup.estimator.estimate(view.landmarks, view.K.cpu().double().numpy())
            if obs is not None:
                code = setup.normalise(torch.as_tensor(obs.expression, dtype=torch.float32))
    renderer = setup.renderer
    return renderer.render_view(view.K, view.camera_to_head, view.height, view.width,
                                renderer.prepare(code))


def bench(setup: Setup, opts: BenchConfig) -> Dict[str, float]:
    """Timed frames -> flat metrics: ``bench.<category>.{ms,std_ms,share}``, ``ms_per_frame``,
    ``samples_per_ray``, ``rays_per_s``, ``psnr_val`` (when the truth is known), overheads."""
    from framework.core.images import psnr

    views = setup.views
    for k in range(opts.warmup):
        render_bench_view(setup, views[k % len(views)])
    PROFILER.frames.clear()
    PROFILER.frame_calls.clear()
    spr, psnrs, pixels = [], [], 0
    PROFILER.enabled = True
    try:
        for k in range(opts.frames):
            view = views[k % len(views)]
            with PROFILER.frame():
                out = render_bench_view(setup, view)
            spr.append(out["samples_per_ray"].mean().item())
            pixels += view.height * view.width
            if view.truth is not None:
                psnrs.append(psnr(torch.mean((out["rgb"] - view.truth) ** 2).item()))
    finally:
        PROFILER.enabled = False
    summary = PROFILER.summary()
    metrics: Dict[str, float] = {}
    for name, row in summary.items():
        if name == "total":
            continue
        metrics.update({f"bench.{name}.ms": row["mean_ms"], f"bench.{name}.std_ms": row["std_ms"],
                        f"bench.{name}.share": row["share"]})
    total_s = sum(f["total"] for f in PROFILER.frames) / 1000.0
    metrics.update({
        "ms_per_frame": summary["total"]["mean_ms"], "ms_per_frame_std": summary["total"]["std_ms"],
        "samples_per_ray": float(np.mean(spr)), "rays_per_s": pixels / total_s,
        "frames": opts.frames, "image_size": views[0].height,
        "timed_calls_per_frame": float(np.mean(PROFILER.frame_calls)),
        "parameters": sum(p.numel() for p in setup.renderer.graph.parameters())})
    if psnrs:
        metrics["psnr_val"] = float(np.mean(psnrs))
    if opts.overhead_rounds:
        metrics.update(overhead(setup, opts, metrics))
    return metrics


def _render_all(setup: Setup, opts: BenchConfig, arm: str) -> float:
    """Seconds to render the views once with the profiler off (``off``), off with its hooks
    removed (``bare``), or on (``on``, each view inside ``PROFILER.frame()``)."""
    views = setup.views[:opts.frames]
    with PROFILER.bare() if arm == "bare" else nullcontext():
        PROFILER.enabled = arm == "on"
        try:
            start = time.perf_counter()
            for view in views:
                with PROFILER.frame():
                    render_bench_view(setup, view)
            return time.perf_counter() - start
        finally:
            PROFILER.enabled = False


def overhead(setup: Setup, opts: BenchConfig, metrics: Mapping[str, float]) -> Dict[str, float]:
    """What the instrumentation costs: the three arms of :func:`_render_all`, interleaved with a
    rotating order (so drift in the machine's load does not favour one arm), medians compared;
    and the per-call bound (see the module docstring)."""
    arms = ("off", "bare", "on")
    seconds: Dict[str, List[float]] = {arm: [] for arm in arms}
    frames = len(PROFILER.frames)
    for r in range(opts.overhead_rounds):
        for arm in arms[r % 3:] + arms[:r % 3]:
            seconds[arm].append(_render_all(setup, opts, arm))
    del PROFILER.frames[frames:], PROFILER.frame_calls[frames:]  # keep the timed frames only
    median = {arm: statistics.median(v) for arm, v in seconds.items()}
    per_call = disabled_call_seconds()
    n = min(opts.frames, len(setup.views))
    bound = metrics["timed_calls_per_frame"] * per_call / (median["bare"] / n)
    return {"overhead_off_pct": 100.0 * (median["off"] / median["bare"] - 1.0),
            "overhead_off_bound_pct": 100.0 * bound,
            "overhead_on_pct": 100.0 * (median["on"] / median["off"] - 1.0),
            "disabled_call_us": 1e6 * per_call}


def disabled_call_seconds(calls: int = 20000) -> float:
    """Extra seconds one timed call costs with the profiler off: a hooked forward of a no-op
    module against an unhooked one, or a disabled section against a bare ``with`` (the larger)."""
    profiler = Profiler(enabled=False)
    module, x = torch.nn.Identity(), torch.zeros(1)
    profiler.time_module(module, "probe")
    null = nullcontext()

    def best(fn) -> float:
        times = []
        for _ in range(5):
            start = time.perf_counter()
            fn()
            times.append(time.perf_counter() - start)
        return min(times)

    def forwards():
        for _ in range(calls):
            module(x)

    def sections():
        for _ in range(calls):
            with profiler.section("probe"):
                pass

    def bare_withs():
        for _ in range(calls):
            with null:
                pass

    hooked = best(forwards)
    with profiler.bare():
        unhooked = best(forwards)
    section = best(sections) - best(bare_withs)
    return max(hooked - unhooked, section, 0.0) / calls


# ------------------------------------------------------------------------------- tables

def describe_components(cfg) -> str:
    """``encoder/deformer/sampler`` names, the short label of an untrained configuration."""
    return "/".join(str(cfg[slot].name) for slot in ("encoder", "deformer", "sampler")
                    if cfg.get(slot) is not None)


def format_table(columns: Mapping[str, Mapping[str, float]]) -> str:
    """Table 4.1 as Markdown: one row per category (ms mean ± std, share), one column per
    configuration; then ms/frame, samples/ray, rays/s and the timer overheads."""
    extra = sorted({k.split(".", 1)[1].rsplit(".", 1)[0] for m in columns.values() for k in m
                    if k.startswith("bench.")} - set(CATEGORIES))
    names = list(columns)
    lines = ["| category | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]

    def row(label: str, cell: Callable[[Mapping[str, float]], str]) -> None:
        lines.append(f"| {label} | " + " | ".join(cell(columns[n]) for n in names) + " |")

    for cat in list(CATEGORIES) + extra:
        row(cat, lambda m, c=cat: (f"{m[f'bench.{c}.ms']:.1f} ± {m[f'bench.{c}.std_ms']:.1f} "
                                   f"({100 * m[f'bench.{c}.share']:.0f}%)")
            if f"bench.{c}.ms" in m else "–")

    def value(key: str, fmt: str) -> Callable[[Mapping[str, float]], str]:
        return lambda m: format(m[key], fmt) if key in m else "–"

    row("**ms / frame**", lambda m: f"**{m['ms_per_frame']:.1f} ± "
        f"{m.get('ms_per_frame_std', math.nan):.1f}**" if "ms_per_frame" in m else "–")
    row("samples / ray", value("samples_per_ray", ".1f"))
    row("rays / s", value("rays_per_s", ",.0f"))
    row("PSNR held-out (dB)", value("psnr_val", ".2f"))
    row("timer overhead off, A/B (%)", value("overhead_off_pct", "+.1f"))
    row("timer overhead off, bound (%)", value("overhead_off_bound_pct", ".3f"))
    row("timer overhead on (%)", value("overhead_on_pct", "+.1f"))
    return "\n".join(lines)
