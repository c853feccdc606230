"""Roundtable: expression-driven NeRF head avatars for VR video conferencing.

``framework`` is the engine: registry, configs, graphs, volume rendering, geometry, data and
tasks. Concrete components live in the ``plugins`` package and in third-party packages.
"""

__version__ = "0.1.0"
