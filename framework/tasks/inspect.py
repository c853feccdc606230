"""``task=inspect``: validate the configured components and report what is registered.

A cheap job (no training) that a sweep can run to check that every combination composes and
builds: it resolves every configured component slot against its schema and writes the choices.
With ``task.reference=<file.md>`` it also writes the config reference (``docs/config.md``).
"""

from dataclasses import dataclass
from pathlib import Path
from typing import Optional

from framework.core import registry
from framework.core.config_reference import reference
from framework.core.contracts import Task
from framework.core.io import write_text
from framework.core.ranges import Rule, check_ranges
from framework.core.registry import ComponentConfig, register
from framework.data.schema import DataConfig
from framework.data.synthetic import SyntheticConfig
from framework.data.video import VideoDataConfig

#: the data sources the reference lists, the shared fields first
DATA_SCHEMAS = (("shared", DataConfig), ("synthetic", SyntheticConfig),
                ("video", VideoDataConfig))

_SLOTS = ("encoder", "deformer", "sampler", "field", "pose")


def shipped_components() -> list:
    """The registry entries this package ships (not a third-party plugin's: the reference
    documents Roundtable), by kind and name."""
    return [e for kind in registry.KINDS for e in sorted(registry.entries(kind),
                                                         key=lambda e: e.name)
            if e.provider.split(".")[0] in ("framework", "plugins")]


@register("task", "inspect")
class InspectTask(Task):
    """Resolve each configured component against its schema; list every registered option."""

    @dataclass
    class Config(ComponentConfig):
        #: write the config reference (every key, its default, its ``#:`` comment) to this
        #: markdown file; null: none.
        reference: Optional[str] = None

        def __post_init__(self) -> None:
            check_ranges("task", self, reference=Rule(lambda v: v is None or v.endswith(".md"),
                                                       "null or a .md file"))

    def run(self, cfg, output_dir):
        if self.cfg.reference:
            write_text(Path(self.cfg.reference), reference(DATA_SCHEMAS, shipped_components()))
            print(f"config reference: {self.cfg.reference}")
        metrics = {}
        for kind in registry.KINDS:
            print(f"{kind:9s} {', '.join(registry.names(kind))}")
        for slot in _SLOTS:
            if cfg.get(slot) is not None:
                resolved = registry.resolve_config(slot, cfg[slot], where=slot)
                print(f"configured {slot}: {resolved.name}")
                metrics[f"registered_{slot}s"] = len(registry.names(slot))
        return metrics
