"""Component registry: one table per kind, each entry a class with its typed config schema.

A component registers under a *kind* (``encoder``, ``deformer``, ...) and a *name*::

    @register("encoder", "fourier")
    class FourierEncoder(Encoder):
        @dataclass
        class Config(ComponentConfig):
            num_frequencies: int = 10

        def __init__(self, cfg: Config, in_dim: int): ...

Registering also stores the schema in Hydra's ConfigStore as ``schema/<kind>/<name>`` (the
fairseq pattern). The option's YAML (``conf/<kind>/<name>.yaml``) starts its defaults list with
``/schema/<kind>/<name>@_here_``, so YAML values and command-line overrides are type-checked
against the dataclass and a misspelt key fails at composition, naming the key.

Configs refer to components by ``name`` (the registry name), never by import path, so a saved
run keeps working when a class moves.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Callable, Dict, List, Mapping, Type

from omegaconf import MISSING, DictConfig, ListConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from framework.core.contracts import KIND_BASES, ComponentConfig
from framework.core.errors import ConfigError, RegistryError

#: The kinds of component. Each is a Hydra config group of the same name.
KINDS = ("encoder", "deformer", "sampler", "field", "pose", "refiner", "task")


@dataclass(frozen=True)
class Entry:
    kind: str
    name: str
    cls: Type[Any]
    config_cls: Type[ComponentConfig]
    provider: str  # the module that registered it, named in duplicate errors

    @property
    def summary(self) -> str:
        """First line of the class docstring, shown by ``task=inspect`` and the docs."""
        doc = (self.cls.__doc__ or "").strip()
        return doc.splitlines()[0] if doc else ""


_TABLES: Dict[str, Dict[str, Entry]] = {kind: {} for kind in KINDS}


def _check_kind(kind: str) -> Dict[str, Entry]:
    if kind not in _TABLES:
        raise RegistryError(f"unknown component kind '{kind}'; kinds: {', '.join(KINDS)}")
    return _TABLES[kind]


def register(kind: str, name: str) -> Callable[[Type[Any]], Type[Any]]:
    """Class decorator: register ``cls`` (with its nested ``Config`` dataclass) as ``kind/name``."""
    table = _check_kind(kind)

    def decorate(cls: Type[Any]) -> Type[Any]:
        config_cls = getattr(cls, "Config", None)
        if config_cls is None or not dataclasses.is_dataclass(config_cls):
            raise TypeError(f"{cls.__qualname__}: a registered component needs a nested "
                            "@dataclass Config (its schema)")
        if not issubclass(config_cls, ComponentConfig):
            raise TypeError(f"{cls.__qualname__}.Config must subclass "
                            "framework.core.registry.ComponentConfig")
        # the kind's contract, checked here so a wrong class fails where it is declared, not
        # as an AttributeError when a graph first calls a method it lacks
        base = KIND_BASES[kind]
        if not issubclass(cls, base):
            raise TypeError(f"{cls.__qualname__}: a registered {kind} must subclass "
                            f"{base.__module__}.{base.__qualname__}")
        missing = sorted(getattr(cls, "__abstractmethods__", ()))
        if missing:
            raise TypeError(f"{cls.__qualname__}: registered as {kind} '{name}' but does not "
                            f"implement {', '.join(missing)}")
        provider = f"{cls.__module__}.{cls.__qualname__}"
        old = table.get(name)
        if old is not None and old.provider != provider:
            raise RegistryError(f"{kind} '{name}' is registered twice: by {old.provider} "
                                f"and by {provider}; rename one of them")
        table[name] = Entry(kind, name, cls, config_cls, provider)
        _store_schema(kind, name, config_cls)
        return cls

    return decorate


def _store_schema(kind: str, name: str, config_cls: Type[ComponentConfig]) -> None:
    from hydra.core.config_store import ConfigStore

    node = OmegaConf.structured(config_cls)
    node.name = name
    ConfigStore.instance().store(group=f"schema/{kind}", name=name, node=node,
                                 provider=config_cls.__module__)


def names(kind: str) -> List[str]:
    return sorted(_check_kind(kind))


def entries(kind: str) -> List[Entry]:
    return [_TABLES[kind][n] for n in names(kind)]


def get(kind: str, name: str) -> Entry:
    table = _check_kind(kind)
    if name not in table:
        choices = ", ".join(sorted(table)) or "(none registered)"
        raise RegistryError(f"{kind} '{name}' is not registered; choices: {choices}")
    return table[name]


def resolve_config(kind: str, cfg: Any, where: str = "") -> ComponentConfig:
    """Merge ``cfg`` (a name, mapping, DictConfig or Config) onto its schema and validate it.

    Returns the dataclass instance, so ``__post_init__`` range checks run. Errors name the key.
    """
    where = where or kind
    if isinstance(cfg, str):
        cfg = {"name": cfg}
    if dataclasses.is_dataclass(cfg) and not isinstance(cfg, type):
        cfg = OmegaConf.structured(cfg)
    if not isinstance(cfg, (Mapping, DictConfig)):
        raise ConfigError(f"{where}: expected a component config with a 'name', got {cfg!r}")
    name = cfg.get("name")
    if name is None or name == MISSING:
        raise ConfigError(f"{where}: no component chosen (missing 'name'); "
                          f"choices: {', '.join(names(kind))}")
    entry = get(kind, str(name))
    try:
        merged = OmegaConf.merge(OmegaConf.structured(entry.config_cls), cfg)
        check_finite(merged, where)
        return OmegaConf.to_object(merged)
    except OmegaConfBaseException as err:
        key = getattr(err, "full_key", None) or ""
        raise ConfigError(f"{where}.{key}: {err.msg if hasattr(err, 'msg') else err}"
                          .replace(f"{where}.:", f"{where}:")) from None


def build(kind: str, cfg: Any, where: str = "", **runtime: Any) -> Any:
    """Construct the component named by ``cfg.name`` with its validated config.

    ``runtime`` carries facts only known at assembly time (input dimension, scene box, number
    of frames) and is passed to the constructor as keyword arguments.
    """
    config = resolve_config(kind, cfg, where)
    entry = get(kind, config.name)
    return entry.cls(config, **runtime)


def check_finite(node: Any, where: str = "") -> None:
    """Reject NaN/inf anywhere in a config tree: a NaN learning rate must fail loudly at start."""
    if isinstance(node, (DictConfig, ListConfig)):
        node = OmegaConf.to_container(node, resolve=False)
    if isinstance(node, Mapping):
        for key, child in node.items():
            check_finite(child, f"{where}.{key}" if where else str(key))
    elif isinstance(node, list):
        for i, child in enumerate(node):
            check_finite(child, f"{where}[{i}]")
    elif isinstance(node, float) and not math.isfinite(node):
        raise ConfigError(f"{where} is {node}; it must be a finite number")
