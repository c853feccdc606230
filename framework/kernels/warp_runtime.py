"""NVIDIA Warp under torch: one ``wp.init``, torch device -> Warp device, zero-copy arrays, and
launches that use every CPU core.

Why a launch helper: Warp's CPU backend runs a launch as one serial loop on the calling thread
(warp 1.20: ``*_cpu_forward_tasks`` is a plain ``for``), but it releases the GIL, so a launch
split into index ranges on a small thread pool uses all cores. Every kernel of this package
therefore takes ``first: int`` as its first argument and works on thread ``wp.tid() + first``.
On CPU, Warp's ``atomic_add`` is a plain ``+=``: ranges that run at the same time must never
write the same element (each kernel states how it partitions its writes). On CUDA there is one
launch on torch's current stream, and atomics are real.

The pool has ``torch.get_num_threads()`` workers, so ``torch.set_num_threads`` (e.g. a
benchmark pinned to one core) bounds the kernels too. torch's OpenMP workers (libgomp) spin for
a while after each parallel torch op and then compete with these threads for the cores;
``OMP_WAIT_POLICY=PASSIVE`` in the environment stops that (measure both: bench/kernels.py
records the setting).
"""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor
from typing import Callable, List, Optional, Sequence

import torch

from framework.core.errors import ConfigError

#: default fewest threads per CPU range: a pool round trip costs ~50 us (far more on a loaded
#: machine), so a range should hold at least ~1 ms of work; per-ray kernels take ~0.5-5 us a
#: thread, cheaper kernels pass a larger ``grain``.
MIN_SPLIT = 2048
#: ranges per worker: rays differ in cost (a ray that misses the head is cheap), so a launch is
#: cut finer than one range per core and the pool balances them.
RANGES_PER_WORKER = 4

_lock = threading.RLock()  # warp() may run under it (ensure_loaded)
_wp = None
_pool: Optional[ThreadPoolExecutor] = None
_pool_size = 0
_loaded = set()


def warp():
    """The ``warp`` module, initialised once (quietly); ConfigError if it is not installed."""
    global _wp
    if _wp is None:
        with _lock:
            if _wp is None:
                try:
                    import warp as wp
                except ImportError as e:
                    raise ConfigError("kernels=warp needs the warp-lang package "
                                      "(pip install warp-lang), or use kernels=torch") from e
                wp.config.log_level = wp.LOG_WARNING  # no banner, no per-module compile log
                wp.init()
                _wp = wp
    return _wp


def warp_device(t: torch.Tensor) -> str:
    """The Warp device of a torch tensor's device: ``cpu`` or ``cuda:<i>``."""
    if t.device.type == "cpu":
        return "cpu"
    if t.device.type == "cuda":
        index = t.device.index if t.device.index is not None else torch.cuda.current_device()
        return f"cuda:{index}"
    raise ConfigError(f"kernels=warp runs on cpu or cuda tensors, got device {t.device}; "
                      "use kernels=torch")


def array(t: torch.Tensor, dtype=None):
    """A Warp view of a contiguous torch tensor (no copy; ``dtype`` e.g. ``wp.vec3`` folds the
    last axis). Gradients are torch's business, so Warp gets no grad array."""
    if not t.is_contiguous():
        raise ValueError("warp_runtime.array needs a contiguous tensor")  # a bug, not user input
    return warp().from_torch(t.detach(), dtype=dtype, requires_grad=False)


def _workers() -> int:
    return max(1, torch.get_num_threads())


def _get_pool() -> ThreadPoolExecutor:
    """The worker pool, rebuilt when ``torch.set_num_threads`` changed the count."""
    global _pool, _pool_size
    with _lock:
        if _pool is None or _pool_size != _workers():
            if _pool is not None:
                _pool.shutdown(wait=True)
            _pool_size = _workers()
            _pool = ThreadPoolExecutor(max_workers=_pool_size, thread_name_prefix="warp-cpu")
        return _pool


def shutdown_pool() -> None:
    """Stop the worker threads (a server that stops leaves no thread behind); the next launch
    starts a new pool."""
    global _pool
    with _lock:
        if _pool is not None:
            _pool.shutdown(wait=True)
            _pool = None


def ensure_loaded(kernel, device: str) -> None:
    """Compile/load the kernel's module before threads launch it (loading is not reentrant)."""
    key = (id(kernel.module), device)
    if key not in _loaded:
        with _lock:
            if key not in _loaded:
                warp().load_module(kernel.module, device=device)
                _loaded.add(key)


def run_parallel(calls: Sequence[Callable[[], None]]) -> None:
    """Run independent CPU launches concurrently (re-raising the first error)."""
    if len(calls) == 1:
        calls[0]()
        return
    for future in [_get_pool().submit(c) for c in calls]:
        future.result()


def ranges(n: int, device: str, grain: int = MIN_SPLIT, align: int = 1) -> List[range]:
    """How a launch of ``n`` threads is cut: one range on CUDA, else up to
    ``RANGES_PER_WORKER`` per CPU worker of at least ``grain`` threads each, every cut at a
    multiple of ``align`` (a kernel whose groups of ``align`` threads write shared elements)."""
    workers = _workers() if device == "cpu" else 1
    parts = 1 if workers == 1 else max(1, min(workers * RANGES_PER_WORKER, n // grain))
    bounds = [min(n, (n * i // parts + align - 1) // align * align) for i in range(parts + 1)]
    return [range(a, b) for a, b in zip(bounds[:-1], bounds[1:]) if b > a]


def launch(kernel, n: int, inputs: Sequence, device: str, grain: int = MIN_SPLIT,
           align: int = 1) -> None:
    """Run ``kernel(first, *inputs)`` over ``n`` threads, split over the CPU cores in ranges of
    at least ``grain`` threads (the kernel must write disjoint elements per thread), or as one
    launch on torch's CUDA stream."""
    if n == 0:
        return
    wp = warp()
    if device != "cpu":
        stream = wp.stream_from_torch(torch.cuda.current_stream(torch.device(device)))
        wp.launch(kernel, dim=n, inputs=[0, *inputs], device=device, stream=stream)
        return
    ensure_loaded(kernel, device)
    run_parallel([lambda r=r: wp.launch(kernel, dim=len(r), inputs=[r.start, *inputs],
                                        device=device)
                  for r in ranges(n, device, grain, align)])
