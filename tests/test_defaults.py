"""One default per value (issue 31): the composed default job is the schema's own defaults, so
``--cfg job``, the dataclasses, the generated reference (docs/config.md) and the running code
agree; and every section range-checks its values at composition."""

import dataclasses

import pytest
from omegaconf import OmegaConf

from framework.core import config as schema
from framework.core import registry
from framework.core.errors import ConfigError
from framework.data.schema import resolve_data_config
from tests.conftest import compose

SECTIONS = {"train": schema.TrainConfig, "evaluate": schema.EvaluateConfig,
            "render": schema.RenderConfig, "stream": schema.StreamConfig,
            "view": schema.ViewConfig, "serve": schema.ServeConfig,
            "export": schema.ExportConfig, "bake": schema.BakeConfig,
            "inference": schema.InferenceConfig, "bench": schema.BenchConfig}


def test_the_default_job_is_the_schema_defaults():
    cfg = compose()
    for section, cls in SECTIONS.items():
        assert OmegaConf.to_container(cfg[section]) == dataclasses.asdict(cls()), section
    data = resolve_data_config(cfg.data)
    assert data == type(data)(name=data.name)


@pytest.mark.parametrize("override, key", [
    ("render.fov=0", "render.fov"), ("render.seats=1", "render.seats"),
    ("render.fps=0", "render.fps"), ("render.turntable_frames=0", "render.turntable_frames"),
    ("export.format=zip", "export.format"), ("data.val_fraction=1.0", "data.val_fraction")])
def test_a_value_out_of_range_names_its_key(override, key):
    cfg = compose([override])
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        OmegaConf.to_object(cfg[key.split(".")[0]]) if key.split(".")[0] != "data" \
            else resolve_data_config(cfg.data)


def test_every_config_with_values_checks_them():
    """Every stage section, data source and component schema that has values defines the
    ``__post_init__`` that range-checks them (``check_ranges``)."""
    from framework.core.discovery import load_plugins
    from framework.data.synthetic import SyntheticConfig
    from framework.data.video import VideoDataConfig

    load_plugins()
    schemas = [*SECTIONS.values(), SyntheticConfig, VideoDataConfig,
               *(e.config_cls for kind in registry.KINDS for e in registry.entries(kind))]
    unchecked = [cls.__qualname__ for cls in schemas
                 if any(f.name != "name" for f in dataclasses.fields(cls))
                 and all("__post_init__" not in vars(c) for c in cls.__mro__
                         if c.__module__ != "framework.core.contracts")]
    assert unchecked == []
