"""Roundtable: expression-driven NeRF head avatars for VR video conferencing.

``framework`` is the engine: registry, configs, graphs, volume rendering, geometry, data and
tasks. Concrete components live in the ``plugins`` package and in third-party packages.
"""

import os

__version__ = "0.1.0"

# torch's OpenMP workers (libgomp) spin after every parallel op by default; between two torch
# ops the fused Warp kernels (framework/kernels/) run on threads of their own, and spinning
# workers take the cores from them (measured in bench/training.py and bench/realtime.py, see
# docs/performance.md). Sleeping workers cost a wake-up per op instead. Set before torch is
# imported; an explicit OMP_WAIT_POLICY in the environment wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
