"""Peak memory of one job, not of the process that happens to run it.

Why: Hydra's basic launcher runs a sweep's jobs one after another in one process, and the
process-wide high-water mark (``ru_maxrss``) never goes down, so every job after a big one would
report the big one's peak. ``run_task`` calls :func:`reset_peak_memory` before each job: on CUDA
the allocator's peak is reset; on Linux the kernel's RSS high-water mark (``VmHWM``) is reset by
writing ``5`` to ``/proc/self/clear_refs`` (Linux >= 4.0). Elsewhere the process-wide maximum is
all there is, and :func:`peak_memory_is_per_job` says so.
"""

from __future__ import annotations

import resource
from pathlib import Path
from typing import Optional

import torch

from framework.core.errors import ConfigError

_CLEAR_REFS = Path("/proc/self/clear_refs")
_STATUS = Path("/proc/self/status")
_MEMINFO = Path("/proc/meminfo")
_CGROUP_LIMIT = Path("/sys/fs/cgroup/memory.max")
_per_job = False


def reset_peak_memory(device: "torch.device | str" = "cpu") -> None:
    """Start a new peak: what :func:`peak_memory_mb` reports from now on."""
    global _per_job
    device = torch.device(device)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
        _per_job = True
        return
    try:
        _CLEAR_REFS.write_text("5")
        _per_job = True
    except OSError:
        _per_job = False


def _process_limit() -> Optional[int]:
    """What this process's own limits leave (``ulimit -v``: RLIMIT_AS less the address space
    in use, ``VmSize``; RLIMIT_DATA less ``VmData``); None without a limit. Why: under
    ``ulimit -v`` the machine's free memory says nothing about what an allocation may take
    (issue 32: a 6.1 GB model passed the check and died in Adam's allocator)."""
    try:
        status = dict(line.split(":", 1) for line in _STATUS.read_text().splitlines()
                      if ":" in line)
    except OSError:
        status = {}
    left = []
    for limit, used in ((resource.RLIMIT_AS, "VmSize"), (resource.RLIMIT_DATA, "VmData")):
        soft = resource.getrlimit(limit)[0]
        if soft != resource.RLIM_INFINITY:
            try:
                in_use = int(status[used].split()[0]) * 1024
            except (KeyError, ValueError, IndexError):
                in_use = 0
            left.append(max(0, soft - in_use))
    return min(left) if left else None


def available_memory_bytes(device: "torch.device | str" = "cpu") -> Optional[int]:
    """What new allocations can still take: free CUDA memory; on Linux the kernel's
    ``MemAvailable``, or less under a cgroup memory limit or this process's own limits
    (RLIMIT_AS, RLIMIT_DATA). None where it cannot be told."""
    device = torch.device(device)
    if device.type == "cuda":
        return int(torch.cuda.mem_get_info(device)[0])
    try:
        info = dict(line.split(":", 1) for line in _MEMINFO.read_text().splitlines())
        available = int(info["MemAvailable"].split()[0]) * 1024
    except (OSError, KeyError, ValueError):
        return None
    try:
        limit = _CGROUP_LIMIT.read_text().strip()
        if limit != "max":
            used = int(_CGROUP_LIMIT.with_name("memory.current").read_text())
            available = min(available, int(limit) - used)
    except (OSError, ValueError):
        pass
    limit = _process_limit()
    return available if limit is None else min(available, limit)


def require_memory(subject: str, nbytes: float, what: str,
                   device: "torch.device | str" = "cpu") -> None:
    """Refuse a size whose allocation (``nbytes``, a lower bound: ``what``) exceeds the memory
    available, before it is allocated: the alternative is minutes of swapping, then a kill.
    ``subject`` names the setting(s) responsible, e.g. ``train.batch_rays=8192``."""
    available = available_memory_bytes(device)
    if available is not None and nbytes > available:
        raise ConfigError(f"{subject} needs at least {gib(nbytes)} of memory ({what}); "
                          f"{device} has {gib(available)} available: lower it")


def gib(nbytes: float) -> str:
    return f"{nbytes / 2**30:.3g} GiB"


def peak_memory_is_per_job(device: "torch.device | str" = "cpu") -> bool:
    return torch.device(device).type == "cuda" or _per_job


def peak_memory_mb(device: "torch.device | str" = "cpu") -> float:
    """Peak memory in MiB since the last reset (CUDA: allocated tensors; CPU: resident set)."""
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 2**20
    if _per_job:
        for line in _STATUS.read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
