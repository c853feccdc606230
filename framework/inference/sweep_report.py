"""The speed/accuracy frontier of a sweep (``task=report sweep_dir=<multirun dir>``).

Collects every job of a Hydra multirun directory (its ``metrics.json``, ``resolved_config.yaml``
and ``.hydra/overrides.yaml``) into ``report.md`` and ``report.csv`` (one row per job, sorted by
cost) and ``frontier.png``: quality (``psnr_val``, ``psnr_novel``: one panel each) against
``ms_per_frame``, the Pareto-optimal jobs (no other job is both at least as good and at least as
cheap, and strictly one of them) joined by the frontier, each point labelled by the overrides
that set it apart from the other jobs. Bench jobs (``task=bench``) are also compared side by side
in Table-4.1 form (``bench_table.md``, one column per configuration).

A sequential sweep times each job at a different moment of a shared machine, so
``task.retime_rounds=N`` (the sweep configs set 3) first re-times every trained job's checkpoint
round-robin in one process and plots that; each job's own timing stays as ``ms_per_frame_job``.

``hydra.callbacks.report`` (``framework.tasks.report.ReportCallback``, set by the sweep
configs in ``conf/experiment/``) writes the same report into ``<sweep dir>/report`` when a
sweep ends.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass
from dataclasses import field as default
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

from framework.core.errors import InputError
from framework.core.io import atomic_path, write_json, write_text
from framework.core.jsonread import read_json
from framework.core.ranges import Rule, at_least, check_ranges
from framework.core.registry import ComponentConfig


@dataclass
class ReportOptions(ComponentConfig):
    """A report's options (``task=report``'s ``task.*``, and :class:`ReportCallback`'s)."""

    #: quality metrics (higher is better), one plot panel and one Pareto front each.
    quality: List[str] = default(default_factory=lambda: ["psnr_val", "psnr_novel"])
    #: cost metric (lower is better) on the x axis.
    cost: str = "ms_per_frame"
    #: > 0: re-time every trained job's checkpoint interleaved with the others, this many
    #: rounds, before reporting (the honest ms/frame comparison of a sequential sweep).
    retime_rounds: int = 0
    #: held-out frames per job and round when re-timing.
    retime_frames: int = 3

    def __post_init__(self) -> None:
        check_ranges("task", self,
                     quality=Rule(lambda v: len(v) > 0, "a list of at least one metric"),
                     retime_rounds=at_least(0), retime_frames=at_least(1))


#: columns of the Markdown table after the label (when some job reports them).
_COLUMNS = ("psnr_val", "psnr_novel", "ssim_val", "ssim_novel", "ms_per_frame", "ms_per_frame_job",
            "samples_per_ray", "train_seconds", "parameters", "peak_memory_mb")


@dataclass
class Job:
    """One finished job of a sweep."""

    path: Path
    overrides: List[str]
    metrics: Dict[str, float]
    label: str = ""


def _read_yaml(path: Path) -> Any:
    from omegaconf import OmegaConf

    try:
        return OmegaConf.to_container(OmegaConf.load(path))
    except Exception as err:
        raise InputError(f"{path} cannot be read: {err}") from None


def collect(sweep_dir: "str | Path", exclude: "str | Path | None" = None
            ) -> tuple[List[Job], List[Path]]:
    """The finished jobs under ``sweep_dir`` (directories with a ``metrics.json``; nested stage
    directories of a job are not jobs) and the job directories without metrics (failed).
    ``exclude``: a directory that is not a job (the report's own run, when it is written
    inside the sweep)."""
    root = Path(sweep_dir)
    skip = Path(exclude).resolve() if exclude is not None else None

    def ours(path: Path) -> bool:
        return skip is not None and (path.resolve() == skip or skip in path.resolve().parents)

    if not root.is_dir():
        raise InputError(f"sweep_dir {root} is not a directory (give the multirun directory "
                         "that holds the jobs, e.g. multirun/2025-01-01/12-00-00.000000)")
    jobs: List[Job] = []
    for path in sorted(root.rglob("metrics.json"), key=lambda p: (len(p.parts), p)):
        job_dir = path.parent  # shallowest first, so a job's own stage directories are skipped
        if ours(job_dir) or any(j.path in job_dir.parents for j in jobs):
            continue
        metrics = read_json(path, "metrics")
        if not isinstance(metrics, dict):
            raise InputError(f"{path}: expected a JSON object of metrics")
        overrides_file = job_dir / ".hydra" / "overrides.yaml"
        overrides = [str(o) for o in _read_yaml(overrides_file)] if overrides_file.is_file() \
            else []
        jobs.append(Job(job_dir, overrides, {k: v for k, v in metrics.items()
                                             if isinstance(v, (int, float))}))
    failed = sorted(p.parent.parent for p in root.rglob(".hydra/overrides.yaml")
                    if not (p.parent.parent / "metrics.json").is_file()
                    and not ours(p.parent.parent))
    jobs.sort(key=lambda j: j.path)
    if not jobs:
        raise InputError(f"no finished jobs (metrics.json) under {root}"
                         + (f"; {len(failed)} job(s) without metrics" if failed else ""))
    _label(jobs)
    return jobs, failed


def _label(jobs: List[Job]) -> None:
    """Label each job by its overrides that not every job shares (its directory name if none)."""
    common = set.intersection(*(set(j.overrides) for j in jobs)) if len(jobs) > 1 else set()
    for job in jobs:
        own = [o for o in job.overrides if o not in common]
        job.label = " ".join(own) or job.path.name


def pareto_front(quality: Sequence[float], cost: Sequence[float]) -> List[bool]:
    """Which points are Pareto-optimal when quality is maximised and cost minimised; points with
    a NaN in either are never optimal."""
    ok = [not (math.isnan(q) or math.isnan(c)) for q, c in zip(quality, cost)]
    front = []
    for i, (q, c) in enumerate(zip(quality, cost)):
        dominated = any(ok[j] and quality[j] >= q and cost[j] <= c
                        and (quality[j] > q or cost[j] < c)
                        for j in range(len(quality)) if j != i)
        front.append(ok[i] and not dominated)
    return front


def _value(job: Job, key: str) -> float:
    v = job.metrics.get(key)
    return float(v) if isinstance(v, (int, float)) else math.nan


def _fmt(v: float) -> str:
    if math.isnan(v):
        return "–"
    return f"{v:,.0f}" if abs(v) >= 1000 else f"{v:.3g}" if abs(v) < 1 else f"{v:.2f}"


@dataclass
class Report:
    jobs: List[Job]
    failed: List[Path]
    quality: List[str]
    cost: str
    front: Dict[str, List[bool]] = default(default_factory=dict)

    def __post_init__(self) -> None:
        for q in self.quality:
            self.front[q] = pareto_front([_value(j, q) for j in self.jobs],
                                         [_value(j, self.cost) for j in self.jobs])

    def order(self) -> List[int]:
        return sorted(range(len(self.jobs)), key=lambda i: (math.isnan(_value(self.jobs[i],
                      self.cost)), _value(self.jobs[i], self.cost)))

    def markdown(self) -> str:
        cols = [c for c in dict.fromkeys((*self.quality, self.cost, *_COLUMNS))
                if any(c in j.metrics for j in self.jobs)]
        head = ["configuration", *cols, *(f"Pareto ({q})" for q in self.quality)]
        lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for i in self.order():
            job = self.jobs[i]
            marks = ["**yes**" if self.front[q][i] else "" for q in self.quality]
            lines.append("| " + " | ".join([f"`{job.label}`", *(_fmt(_value(job, c))
                                                                 for c in cols), *marks]) + " |")
        for path in self.failed:
            lines.append(f"\nfailed (no metrics.json): `{path.name}`")
        return "\n".join(lines)

    def frontier_text(self) -> str:
        out = []
        for q in self.quality:
            best = [self.jobs[i] for i in self.order() if self.front[q][i]]
            if best:
                out.append(f"Pareto-optimal for {q} vs {self.cost}: " + "; ".join(
                    f"`{j.label}` ({q} {_fmt(_value(j, q))}, "
                    f"{self.cost} {_fmt(_value(j, self.cost))})"
                    for j in best))
        return "\n".join(out)

    def csv(self) -> str:
        keys = sorted({k for j in self.jobs for k in j.metrics})
        buf = io.StringIO()
        writer = csv.writer(buf)
        writer.writerow(["job", "label", "overrides", *keys,
                         *(f"pareto_{q}" for q in self.quality)])
        for i in self.order():
            job = self.jobs[i]
            writer.writerow([job.path.name, job.label, " ".join(job.overrides),
                             *(job.metrics.get(k, "") for k in keys),
                             *(int(self.front[q][i]) for q in self.quality)])
        return buf.getvalue()

    def plot(self, path: Path, title: str) -> bool:
        """``frontier.png``: one panel per quality metric some job reports; False if none."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        panels = [q for q in self.quality
                  if any(not math.isnan(_value(j, q)) for j in self.jobs)]
        if not panels:
            return False
        fig, axes = plt.subplots(1, len(panels), figsize=(7.5 * len(panels), 5.5), squeeze=False)
        for ax, q in zip(axes[0], panels):
            xs = [_value(j, self.cost) for j in self.jobs]
            ys = [_value(j, q) for j in self.jobs]
            on = self.front[q]
            ax.scatter([x for x, o in zip(xs, on) if not o], [y for y, o in zip(ys, on) if not o],
                       c="0.6", s=25, label="dominated")
            best = sorted((x, y) for x, y, o in zip(xs, ys, on) if o)
            ax.scatter([b[0] for b in best], [b[1] for b in best], c="C3", s=40, zorder=3,
                       label="Pareto-optimal")
            if best:
                ax.step([b[0] for b in best], [b[1] for b in best], where="post", c="C3", lw=1)
            for job, x, y in zip(self.jobs, xs, ys):
                if not (math.isnan(x) or math.isnan(y)):
                    ax.annotate(job.label, (x, y), fontsize=6, xytext=(3, 3),
                                textcoords="offset points")
            finite = [x for x in xs if x > 0 and not math.isnan(x)]
            if finite and max(finite) > 10 * min(finite):
                ax.set_xscale("log")
            ax.set_xlabel(f"{self.cost} (lower is better)")
            ax.set_ylabel(f"{q} (dB, higher is better)")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7, loc="lower right")
        fig.suptitle(title, fontsize=9)
        fig.tight_layout()
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=130)
        plt.close(fig)
        return True


def _checkpoint(job: Job) -> Optional[Path]:
    for path in (job.path / "train" / "checkpoint.pt", job.path / "checkpoint.pt"):
        if path.is_file():
            return path
    return None


def retime(jobs: List[Job], rounds: int, frames: int) -> str:
    """Replace each trained job's ``ms_per_frame`` by an interleaved re-timing of its checkpoint
    (``evaluation.interleaved_ms_per_frame``); its own timing moves to ``ms_per_frame_job``.
    Returns the sentence the report prints about it."""
    from framework.inference.evaluation import interleaved_ms_per_frame

    trained = {str(j.path): c for j in jobs if (c := _checkpoint(j)) is not None}
    if not trained:
        return ""
    ms = interleaved_ms_per_frame(trained, rounds, frames)
    for job in jobs:
        if str(job.path) in ms:
            job.metrics["ms_per_frame_job"] = job.metrics.get("ms_per_frame", math.nan)
            job.metrics["ms_per_frame"] = ms[str(job.path)]
    return (f"ms_per_frame: re-timed after the sweep, the {len(ms)} checkpoints interleaved in "
            f"one process ({rounds} rounds x {frames} held-out frames each, median); "
            "ms_per_frame_job is each job's own timing, taken at a different moment.")


def write_report(sweep_dir: "str | Path", out_dir: "str | Path",
                 opts: Optional[ReportOptions] = None) -> Dict[str, float]:
    """Collect ``sweep_dir`` and write report.md/.csv/.json, frontier.png (and bench_table.md
    for bench jobs) into ``out_dir``; print the tables; returns summary metrics.
    ``opts.retime_rounds > 0``: re-time the trained jobs side by side first (:func:`retime`)."""
    from framework.inference.frame_profile import format_table

    opts = opts or ReportOptions()
    quality = opts.quality
    jobs, failed = collect(sweep_dir, exclude=out_dir)
    note = retime(jobs, opts.retime_rounds, opts.retime_frames) if opts.retime_rounds > 0 else ""
    report = Report(jobs, failed, list(quality), opts.cost)
    out = Path(out_dir)
    title = f"{Path(sweep_dir).resolve()} ({len(jobs)} jobs)"
    table = report.markdown()
    frontier = report.frontier_text()
    plotted = report.plot(out / "frontier.png", title)
    write_text(out / "report.md", f"# Sweep report: {title}\n\n{table}\n\n{note}\n\n{frontier}\n"
               + ("\n![frontier](frontier.png)\n" if plotted else ""))
    write_text(out / "report.csv", report.csv())
    write_json(out / "report.json", [{"job": j.path.name, "label": j.label,
                                      "overrides": j.overrides, "metrics": j.metrics,
                                      **{f"pareto_{q}": report.front[q][i] for q in quality}}
                                     for i, j in enumerate(jobs)])
    print(table)
    if note:
        print(note)
    if frontier:
        print(frontier)
    bench_jobs = [j for j in jobs if any(k.startswith("bench.") for k in j.metrics)]
    if bench_jobs:
        bench_table = format_table({j.label: j.metrics for j in bench_jobs})
        write_text(out / "bench_table.md", bench_table + "\n")
        print(bench_table)
    print(f"report: {out / 'report.md'}" + (f", {out / 'frontier.png'}" if plotted else ""))
    return {"jobs": len(jobs), "failed_jobs": len(failed),
            **{f"pareto_{q}": sum(report.front[q]) for q in quality}}


