"""Fused kernels (NVIDIA Warp) for the render and training hot paths.

Each kernel has a torch implementation that stays the reference and the fallback; the option
``kernels: torch | warp`` (default ``warp``) picks one. The same Warp source runs on ``cpu``
(all cores, see ``warp_runtime``) and on ``cuda``; torch and Warp share memory (no copies).

* ``hash_encoding``: Instant-NGP hash encoding forward + backward (``HashEncoder``'s layout).
* ``compositing``: the packed compositor forward + backward (``framework.rendering.compositing.composite``).
* ``march``: the fused inference marcher for a baked field (occupancy DDA, per-frame warp grid,
  sparse baked grid, early termination), with its plain-torch reference.

The kernel modules import ``warp`` when they are imported; this package itself does not, so
``kernels=torch`` never needs it.
"""

from framework.core.config import KERNELS as BACKENDS
from framework.core.errors import ConfigError


def check_backend(value: str, key: str = "kernels") -> str:
    """``value`` if it names a backend, else a one-line ConfigError naming ``key``."""
    if value not in BACKENDS:
        raise ConfigError(f"{key} '{value}' is not one of {', '.join(BACKENDS)}")
    return value
