"""Optional dependencies (the package's extras): imported where a task needs them, or one line
saying how to install them -- never an ImportError traceback from deep inside a task."""

from __future__ import annotations

import importlib
from types import ModuleType

from framework.core.errors import ConfigError


def import_extra(module: str, task: str, extra: str = "live") -> ModuleType:
    """``module``, or a ConfigError naming ``task``, the missing package and the extra."""
    try:
        return importlib.import_module(module)
    except ImportError as err:
        raise ConfigError(f"{task} needs {err.name}: pip install '.[{extra}]'") from None
