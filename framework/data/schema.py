"""The shared schema of every ``data=`` option, and how options register theirs.

``data`` is not a registry kind (a data source is not a component the graph builds), but its
options still get typed schemas in Hydra's ConfigStore (``schema/data/<name>``), so
``data.image_size=abc`` or a misspelt key fails at composition, naming the key.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Callable, Dict, Mapping, Optional, Type, TypeVar

from omegaconf import MISSING, DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from framework.core.errors import ConfigError
from framework.core.ranges import Rule, check_ranges, one_of, within

T = TypeVar("T", bound="DataConfig")


@dataclass
class DataConfig:
    """Fields every data source shares: what the written dataset looks like and where it goes."""

    #: the option's name (``synthetic``, ``video``): picks the schema when resolving.
    name: str = MISSING
    #: side of the square crop written to the dataset, in pixels.
    image_size: int = 64
    #: share of the frames (the last ones, by order) held out as ``val``: the field's
    #: self-reenactment protocol holds out the end of the clip (``held_out_split``).
    val_fraction: float = 0.1
    #: which frames are held out: ``last`` (the end of the clip, as INSTA/FlashAvatar) or
    #: ``yaw`` (the most turned to one side: scores the seats' angles on a real clip).
    held_out: str = "last"
    #: the expression codes the avatar is driven by: ``fit`` (the face model's coefficients,
    #: fitted with the poses) or ``blendshapes`` (MediaPipe's 52 ARKit scores, real clips
    #: only; the live path then computes them too).
    codes: str = "fit"
    #: where the dataset is written; null: ``<run output dir>/dataset``.
    dataset_dir: Optional[str] = None
    #: the main job reuses a dataset preprocessed before from the same inputs, kept here
    #: (``framework/data/cache.py``); null: always preprocess. The sweeps set it.
    cache_dir: Optional[str] = None
    #: replace a dataset already at the output location (else ``task=preprocess`` refuses).
    overwrite: bool = False

    def __post_init__(self) -> None:
        check_ranges("data", self, image_size=within(16, 4096),
                     val_fraction=Rule(lambda v: 0.0 <= v < 1.0, "in [0, 1)"),
                     codes=one_of(CODE_SOURCES), held_out=one_of(("last", "yaw")))


#: where a dataset's expression codes come from (``data.codes``)
CODE_SOURCES = ("fit", "blendshapes")

_SCHEMAS: Dict[str, Type[DataConfig]] = {}


def data_schema(name: str) -> Callable[[Type[T]], Type[T]]:
    """Class decorator: store a ``DataConfig`` subclass as ``schema/data/<name>``."""

    def decorate(cls: Type[T]) -> Type[T]:
        from hydra.core.config_store import ConfigStore

        if not (dataclasses.is_dataclass(cls) and issubclass(cls, DataConfig)):
            raise TypeError(f"{cls.__qualname__}: a data schema is a dataclass subclassing "
                            "framework.data.schema.DataConfig")
        old = _SCHEMAS.get(name)
        if old is not None and old is not cls:
            raise ConfigError(f"data schema '{name}' is defined twice: by "
                              f"{old.__module__}.{old.__qualname__} and by "
                              f"{cls.__module__}.{cls.__qualname__}")
        _SCHEMAS[name] = cls
        node = OmegaConf.structured(cls)
        node.name = name
        ConfigStore.instance().store(group="schema/data", name=name, node=node,
                                     provider=cls.__module__)
        return cls

    return decorate


def resolve_data_config(cfg: Any) -> DataConfig:
    """Merge a ``data`` node (DictConfig, mapping or dataclass) onto its schema; validate it."""
    if dataclasses.is_dataclass(cfg) and not isinstance(cfg, type):
        cfg = OmegaConf.structured(cfg)
    if not isinstance(cfg, (Mapping, DictConfig)):
        raise ConfigError(f"data: expected a data config with a 'name', got {cfg!r}")
    name = cfg.get("name")
    if name is None or name == MISSING or str(name) not in _SCHEMAS:
        raise ConfigError(f"data: unknown data source {name!r}; choices: "
                          f"{', '.join(sorted(_SCHEMAS)) or '(none registered)'}")
    try:
        merged = OmegaConf.merge(OmegaConf.structured(_SCHEMAS[str(name)]), cfg)
        return OmegaConf.to_object(merged)
    except OmegaConfBaseException as err:
        key = getattr(err, "full_key", None) or ""
        raise ConfigError(f"data.{key}: {getattr(err, 'msg', err)}") from None
