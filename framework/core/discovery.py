"""Finding components: the built-in ``plugins`` package and third-party entry points.

A third-party package declares, in its ``pyproject.toml``::

    [project.entry-points."roundtable.plugins"]
    my_plugin = "my_package:roundtable_plugin"

``roundtable_plugin()`` imports the modules that register its components and returns its config
directory (a path, or ``pkg://my_package.conf``), or None. :func:`load_plugins` calls every such
entry point once per process, and a Hydra ``SearchPathPlugin`` appends their config directories,
so ``python -m framework.run encoder=my_encoder`` and ``--help`` see the new options. Entry points
(not Hydra's ``hydra_plugins`` namespace scan) are used because they also work for editable
installs. A plugin that fails to load is reported by name and skipped; the others still load.

It is idempotent and cheap after the first call, so tasks call it too: Hydra's joblib launcher
runs jobs in fresh processes whose registry is empty.
"""

from __future__ import annotations

import importlib
import pkgutil
import sys
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from pathlib import Path
from typing import Dict, List, Optional

ENTRY_POINT_GROUP = "roundtable.plugins"


@dataclass
class LoadReport:
    config_dirs: List[str] = field(default_factory=list)
    failed: Dict[str, str] = field(default_factory=dict)  # plugin name -> error
    versions: Dict[str, str] = field(default_factory=dict)  # distribution -> version


_report: Optional[LoadReport] = None


#: the packages whose every module registers built-in components; named, not imported, here:
#: ``core`` stands below them (tests/test_layers.py), they are found like entry points
BUILTIN_PACKAGES = ("plugins", "framework.tasks")


def _import_builtin_plugins() -> None:
    """Import every module under ``plugins/`` and ``framework/tasks/``: dropping a file there
    registers its components."""
    for package in map(importlib.import_module, BUILTIN_PACKAGES):
        for info in pkgutil.walk_packages(package.__path__, prefix=f"{package.__name__}."):
            importlib.import_module(info.name)


def _config_dir_of(result: object) -> Optional[str]:
    if result is None:
        return None
    text = str(result)
    if text.startswith(("pkg://", "file://")):
        return text
    return f"file://{Path(text).resolve()}"


def load_plugins() -> LoadReport:
    """Register built-in and third-party components; returns what loaded and what failed."""
    global _report
    if _report is not None:
        return _report
    from framework.core.config import register_schema

    report = LoadReport()
    register_schema()
    _import_builtin_plugins()
    import framework

    report.versions["roundtable"] = framework.__version__
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        try:
            config_dir = _config_dir_of(ep.load()())
        except Exception as err:  # a broken plugin must not break the others
            report.failed[ep.name] = f"{type(err).__name__}: {err}"
            print(f"roundtable: plugin '{ep.name}' ({ep.value}) failed to load and is skipped: "
                  f"{type(err).__name__}: {err}", file=sys.stderr)
            continue
        if config_dir:
            report.config_dirs.append(config_dir)
        if ep.dist is not None:
            report.versions[ep.dist.name] = ep.dist.version
    _register_search_path(report.config_dirs)
    _report = report
    return report


def _register_search_path(config_dirs: List[str]) -> None:
    from hydra.core.config_search_path import ConfigSearchPath
    from hydra.core.plugins import Plugins
    from hydra.plugins.search_path_plugin import SearchPathPlugin

    class RoundtablePluginSearchPath(SearchPathPlugin):
        def manipulate_search_path(self, search_path: ConfigSearchPath) -> None:
            for path in config_dirs:
                search_path.append(provider="roundtable-plugin", path=path)

    Plugins.instance().register(RoundtablePluginSearchPath)
