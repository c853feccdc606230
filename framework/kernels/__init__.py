"""Fused kernels (NVIDIA Warp) for the render and training hot paths.

Each kernel has a torch implementation that stays the reference and the fallback; the option
``kernels: torch | warp`` (default ``warp``) picks one. The same Warp source runs on ``cpu``
(all cores, see ``warp_runtime``) and on ``cuda``; torch and Warp share memory (no copies).

* ``hash_encoding``: Instant-NGP hash encoding forward + backward (``HashEncoder``'s layout).
* ``composite_warp``: the packed compositor forward + backward (``framework.rendering.compositing.composite``).
* ``march``: the fused inference marcher for a baked field (occupancy DDA, per-frame warp grid,
  sparse baked grid, early termination), with its plain-torch reference.

The kernel modules import ``warp`` when they are imported; this package itself does not, so
``kernels=torch`` never needs it. The choice is made once, as an object, where a graph's user is
built: ``COMPOSITORS`` (framework/rendering/compositing.py) for the Trainer and the Renderer,
``BAKED_MARCHERS`` (``march``) for a direct march, the hash encoder's own ``encoder.kernels``
(saved with the avatar) when the encoder is built.
"""
