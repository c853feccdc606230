"""Per-category timers for a render, the categories of the thesis' Table 4.1.

``model.encoding``, ``model.deformation``, ``model.canonical`` (the field's MLPs, i.e. the field
minus its encoding), ``render.raymarching`` (the sampler), ``render.composite``, ``render.other``
(everything else in a frame: the Python in between, ray generation, gathers) and ``pose`` on the
live path. Timers synchronise CUDA when enabled so GPU work is charged to the right category;
when disabled a section is one attribute check and a module hook two. ``bare()`` removes the
module hooks for a while, so a bench can measure what the instrumentation costs when it is off.
"""

from __future__ import annotations

import time
import weakref
from collections import defaultdict
from contextlib import contextmanager, nullcontext
from typing import ContextManager, Dict, Iterator, List

import torch

CATEGORIES = ("model.encoding", "model.deformation", "model.canonical", "render.raymarching",
              "render.composite", "render.other")


def _sync() -> None:
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        torch.cuda.synchronize()


class Profiler:
    """Accumulates seconds per section; ``frame()`` brackets one image and derives categories.

    Time is charged exclusively: a timer nested in another (the field's encoder inside the field,
    an early-termination density query inside the sampler) is subtracted from the enclosing one,
    so the categories add up to the frame's total and nothing is counted twice.
    """

    def __init__(self, enabled: bool = False):
        self.enabled = enabled
        self._open: Dict[str, float] = defaultdict(float)
        self._children: List[float] = []  # per open timer: seconds of its nested timers
        self.frames: List[Dict[str, float]] = []
        #: timed calls (sections and module forwards) in the current frame, and per stored frame
        self.calls = 0
        self.frame_calls: List[int] = []
        self._hooks: "weakref.WeakKeyDictionary[torch.nn.Module, List]" = \
            weakref.WeakKeyDictionary()

    def _start(self) -> float:
        _sync()
        self._children.append(0.0)
        return time.perf_counter()

    def _stop(self, name: str, start: float) -> float:
        _sync()
        elapsed = time.perf_counter() - start
        self._open[name] += elapsed - self._children.pop()
        if self._children:
            self._children[-1] += elapsed
        self.calls += 1
        return elapsed

    def section(self, name: str) -> ContextManager[None]:
        """Charge the ``with`` block to ``name``; disabled: a shared no-op context."""
        return self._timed(name) if self.enabled else _NULL

    @contextmanager
    def _timed(self, name: str) -> Iterator[None]:
        start = self._start()
        try:
            yield
        finally:
            self._stop(name, start)

    def time_module(self, module: torch.nn.Module, name: str) -> None:
        """Charge every forward of ``module`` to section ``name`` (via forward hooks), so a
        component is timed without knowing about the profiler."""
        starts: List[float] = []

        def before(*_):
            if self.enabled:
                starts.append(self._start())

        def after(*_):
            if self.enabled and starts:
                self._stop(name, starts.pop())

        handles = [module.register_forward_pre_hook(before), module.register_forward_hook(after)]
        self._hooks.setdefault(module, []).append((name, handles))

    @contextmanager
    def bare(self) -> Iterator[None]:
        """Remove every module hook for the ``with`` block (the uninstrumented baseline of the
        overhead check), then put them back."""
        timed = [(module, name) for module, entries in list(self._hooks.items())
                 for name, _ in entries]
        for entries in list(self._hooks.values()):
            for _, handles in entries:
                for handle in handles:
                    handle.remove()
        self._hooks.clear()
        try:
            yield
        finally:
            for module, name in timed:
                self.time_module(module, name)

    @contextmanager
    def frame(self) -> Iterator[None]:
        """Time one image end to end; on exit, store its per-category milliseconds.

        ``model.field`` (the field's forward and density queries, its encoder excluded) is
        reported as ``model.canonical``; what no timer claims is ``render.other``.
        """
        if not self.enabled:
            yield
            return
        self._open.clear()
        self._children.clear()
        self.calls = 0
        start = self._start()
        try:
            yield
        finally:
            total = self._stop("render.other", start)
        ms = {k: 1000.0 * v for k, v in self._open.items()}
        ms["model.canonical"] = ms.get("model.canonical", 0.0) + ms.pop("model.field", 0.0)
        out = {c: ms.pop(c, 0.0) for c in CATEGORIES}
        out.update(ms)  # extra sections (e.g. "pose") stay as they are
        out["total"] = 1000.0 * total
        self.frames.append(out)
        self.frame_calls.append(self.calls - 1)  # the frame's own timer excluded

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


_NULL = nullcontext()

#: The profiler of the current process: the graph's modules report to it.
PROFILER = Profiler()
