"""``~`` in a path value: expanded to the home folder, on the command line and in the config.

Why: a shell expands ``~`` only at the start of a word, so ``export.signing_key=~/me.key``
reaches Hydra with the ``~``, where the override grammar cannot parse it; quoted, nothing ever
expanded it and a key went into a folder literally named ``~`` (issue 33). Every value that
starts with ``~`` is a home path (no other key's value begins so), so the rule is by value,
for every path key alike: :func:`expand_overrides` rewrites the command line before Hydra
parses it (the run folder, ``hydra.run.dir``, included), :func:`expand_config` the composed
config (values from YAML files).
"""

from __future__ import annotations

import os
import re
from typing import List

from omegaconf import DictConfig, ListConfig, OmegaConf

#: ``key=~...``, ``key='~...'`` or ``key="~..."`` (a leading ``+``/``++``/``~`` on the key kept)
_OVERRIDE = re.compile(r"^(?P<key>[^=\s'\"]+=)(?P<quote>['\"]?)(?P<value>~[^'\"]*)(?P=quote)$")


def expanded(value: str) -> str:
    """``value`` with a leading ``~`` (``~`` or ``~user``) made the absolute home path."""
    return os.path.expanduser(value) if value.startswith("~") else value


def expand_overrides(argv: List[str]) -> List[str]:
    """Command-line arguments with each ``key=~...`` override's value expanded and quoted for
    Hydra (``export.signing_key='/home/ada/.roundtable/me.key'``); other arguments as given."""
    out = []
    for arg in argv:
        match = _OVERRIDE.match(arg)
        if match is None or "," in match["value"]:  # a sweep's list is left to Hydra
            out.append(arg)
            continue
        value = expanded(match["value"]).replace("\\", "\\\\").replace("'", "\\'")
        out.append(f"{match['key']}'{value}'")
    return out


def expand_config(cfg) -> None:
    """Expand every string value of ``cfg`` (a DictConfig or ListConfig) that starts with
    ``~``, in place (interpolations and missing values left as they are)."""
    keys = list(cfg.keys()) if isinstance(cfg, DictConfig) else range(len(cfg))
    for key in keys:
        if OmegaConf.is_missing(cfg, key) or OmegaConf.is_interpolation(cfg, key):
            continue
        value = cfg[key]
        if isinstance(value, (DictConfig, ListConfig)):
            expand_config(value)
        elif isinstance(value, str) and value.startswith("~"):
            cfg[key] = expanded(value)
