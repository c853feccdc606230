"""``task=inspect``: validate the configured components and report what is registered.

A cheap job (no training) that a sweep can run to check that every combination composes and
builds: it resolves every configured component slot against its schema and writes the choices.
"""

from framework.core import registry
from framework.core.contracts import Task
from framework.core.registry import register

_SLOTS = ("encoder", "deformer", "sampler", "field", "pose")


@register("task", "inspect")
class InspectTask(Task):
    """Resolve each configured component against its schema; list every registered option."""

    def run(self, cfg, output_dir):
        metrics = {}
        for kind in registry.KINDS:
            print(f"{kind:9s} {', '.join(registry.names(kind))}")
        for slot in _SLOTS:
            if cfg.get(slot) is not None:
                resolved = registry.resolve_config(slot, cfg[slot], where=slot)
                print(f"configured {slot}: {resolved.name}")
                metrics[f"registered_{slot}s"] = len(registry.names(slot))
        return metrics
