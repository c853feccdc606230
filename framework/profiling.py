"""Per-category timers for a render, the categories of the thesis' Table 4.1.

``model.encoding``, ``model.deformation``, ``model.canonical`` (the field's MLPs, i.e. the field
minus its encoding), ``render.raymarching`` (the sampler), ``render.composite``, ``render.other``
(everything else in a frame: the Python in between, ray generation, gathers) and ``pose`` on the
live path. Timers synchronise CUDA when enabled so GPU work is charged to the right category;
when disabled a section is one attribute check.
"""

from __future__ import annotations

import time
from collections import defaultdict
from contextlib import contextmanager
from typing import Dict, Iterator, List

import torch

CATEGORIES = ("model.encoding", "model.deformation", "model.canonical", "render.raymarching",
              "render.composite", "render.other")


def _sync() -> None:
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        torch.cuda.synchronize()


class Profiler:
    """Accumulates seconds per section; ``frame()`` brackets one image and derives categories."""

    def __init__(self, enabled: bool = False):
        self.enabled = enabled
        self._open: Dict[str, float] = defaultdict(float)
        self.frames: List[Dict[str, float]] = []

    @contextmanager
    def section(self, name: str) -> Iterator[None]:
        if not self.enabled:
            yield
            return
        _sync()
        start = time.perf_counter()
        try:
            yield
        finally:
            _sync()
            self._open[name] += time.perf_counter() - start

    def time_module(self, module: torch.nn.Module, name: str) -> None:
        """Charge every forward of ``module`` to section ``name`` (via forward hooks), so a
        component is timed without knowing about the profiler."""
        starts: List[float] = []

        def before(*_):
            if self.enabled:
                _sync()
                starts.append(time.perf_counter())

        def after(*_):
            if self.enabled and starts:
                _sync()
                self._open[name] += time.perf_counter() - starts.pop()

        module.register_forward_pre_hook(before)
        module.register_forward_hook(after)

    @contextmanager
    def frame(self) -> Iterator[None]:
        """Time one image end to end; on exit, store its per-category milliseconds."""
        if not self.enabled:
            yield
            return
        self._open.clear()
        with self.section("total"):
            yield
        raw = dict(self._open)
        ms = {k: 1000.0 * v for k, v in raw.items()}
        field_ms = ms.pop("model.field", 0.0)
        total = ms.pop("total")
        out = {c: ms.pop(c, 0.0) for c in CATEGORIES}
        out["model.canonical"] = max(field_ms - out["model.encoding"], 0.0)
        out.update(ms)  # extra sections (e.g. "pose") stay as they are
        out["render.other"] = max(total - sum(v for k, v in out.items()
                                              if k != "render.other"), 0.0)
        out["total"] = total
        self.frames.append(out)

    def summary(self) -> Dict[str, Dict[str, float]]:
        """Mean and std (ms) and share of the total per category over the recorded frames."""
        if not self.frames:
            return {}
        keys = sorted({k for f in self.frames for k in f})
        values = {k: torch.tensor([f.get(k, 0.0) for f in self.frames], dtype=torch.float64)
                  for k in keys}
        total = values["total"].mean().item()
        return {k: {"mean_ms": v.mean().item(),
                    "std_ms": v.std().item() if len(v) > 1 else 0.0,
                    "share": v.mean().item() / total if total > 0 else 0.0}
                for k, v in values.items()}


#: The profiler of the current process: the graph's modules report to it.
PROFILER = Profiler()
