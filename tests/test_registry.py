"""Registry: registration, duplicates, unknown names, schema validation, NaN rejection."""

from dataclasses import dataclass

import pytest
from omegaconf import OmegaConf

from framework.core import registry
from framework.core.contracts import Encoder
from framework.core.errors import ConfigError, RegistryError
from framework.core.registry import ComponentConfig, register


def _make(name: str, module: str = "tests.fake"):
    class Fake(Encoder):
        @dataclass
        class Config(ComponentConfig):
            width: int = 3
            rate: float = 0.5

            def __post_init__(self):
                if self.width < 1:
                    raise ConfigError(f"encoder.width must be >= 1, got {self.width}")

        def __init__(self, cfg, in_dim):
            super().__init__()
            self.cfg, self.in_dim, self.out_dim = cfg, in_dim, cfg.width

    Fake.__module__ = module
    Fake.__qualname__ = f"Fake_{name}"
    return Fake


@pytest.fixture
def scratch_name():
    name = "zz_test_encoder"
    yield name
    registry._TABLES["encoder"].pop(name, None)


def test_register_and_build_passes_runtime_facts(scratch_name):
    register("encoder", scratch_name)(_make(scratch_name))
    enc = registry.build("encoder", {"name": scratch_name, "width": 7}, in_dim=3)
    assert (enc.in_dim, enc.out_dim, enc.cfg.rate) == (3, 7, 0.5)
    assert scratch_name in registry.names("encoder")


def test_schema_lands_in_config_store(scratch_name):
    from hydra.core.config_store import ConfigStore

    register("encoder", scratch_name)(_make(scratch_name))
    node = ConfigStore.instance().load(f"schema/encoder/{scratch_name}.yaml").node
    assert node.name == scratch_name and node.width == 3


def test_duplicate_name_names_both_providers(scratch_name):
    register("encoder", scratch_name)(_make(scratch_name, "pkg_a.mod"))
    with pytest.raises(RegistryError) as err:
        register("encoder", scratch_name)(_make(scratch_name, "pkg_b.mod"))
    assert "pkg_a.mod" in str(err.value) and "pkg_b.mod" in str(err.value)


def test_reregistering_the_same_class_is_idempotent(scratch_name):
    cls = _make(scratch_name)
    register("encoder", scratch_name)(cls)
    register("encoder", scratch_name)(cls)  # e.g. a module imported twice


def test_unknown_name_lists_choices():
    from framework.core.discovery import load_plugins

    load_plugins()
    with pytest.raises(RegistryError, match=r"encoder 'hsh' is not registered; choices: .*identity"):
        registry.build("encoder", {"name": "hsh"}, in_dim=3)


def test_unknown_kind():
    with pytest.raises(RegistryError, match="unknown component kind 'encodr'"):
        registry.names("encodr")


def test_misspelt_key_and_wrong_type_name_the_key(scratch_name):
    register("encoder", scratch_name)(_make(scratch_name))
    with pytest.raises(ConfigError, match="widht"):
        registry.build("encoder", {"name": scratch_name, "widht": 3}, in_dim=3)
    with pytest.raises(ConfigError, match="width"):
        registry.build("encoder", {"name": scratch_name, "width": "wide"}, in_dim=3)


def test_range_check_in_post_init(scratch_name):
    register("encoder", scratch_name)(_make(scratch_name))
    with pytest.raises(ConfigError, match="width must be >= 1"):
        registry.build("encoder", {"name": scratch_name, "width": 0}, in_dim=3)


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_values_are_rejected_with_their_key(scratch_name, bad):
    register("encoder", scratch_name)(_make(scratch_name))
    with pytest.raises(ConfigError, match=r"encoder\.rate is"):
        registry.build("encoder", {"name": scratch_name, "rate": bad}, in_dim=3)


def test_check_finite_walks_nested_lists():
    cfg = OmegaConf.create({"a": {"b": [1.0, {"c": float("nan")}]}})
    with pytest.raises(ConfigError, match=r"a\.b\[1\]\.c is nan"):
        registry.check_finite(cfg)


def test_missing_name_lists_choices():
    with pytest.raises(ConfigError, match="no component chosen"):
        registry.build("encoder", {}, in_dim=3)


def test_registration_requires_a_schema():
    class NoConfig(Encoder):
        pass

    with pytest.raises(TypeError, match="nested @dataclass Config"):
        register("encoder", "zz_no_config")(NoConfig)


def test_register_checks_the_kind_base_class_and_abstract_methods(scratch_name):
    """A class that is not its kind's contract fails where it is declared, not later."""
    from dataclasses import dataclass

    from framework.core.contracts import Field

    class NotAnEncoder:
        @dataclass
        class Config(ComponentConfig):
            pass

    with pytest.raises(TypeError, match="must subclass framework.core.contracts.Encoder"):
        register("encoder", scratch_name)(NotAnEncoder)

    class HalfAField(Field):  # no forward / density
        @dataclass
        class Config(ComponentConfig):
            pass

    with pytest.raises(TypeError, match="does not implement density, forward"):
        register("field", scratch_name)(HalfAField)
