"""Entry point: ``python -m framework.run [task=<name>] [overrides]`` (also ``-m`` sweeps).

Plugins (built-in and third-party) are loaded *before* Hydra composes, so their schemas and
config directories take part in composition, ``--help`` and override checking.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any, List

import hydra
from omegaconf import DictConfig, OmegaConf

from framework import registry
from framework.discovery import load_plugins
from framework.errors import RoundtableError
from framework.io import write_json, write_text

#: Installed (and checked-out) configs; ``conf`` is shipped as a package for non-editable installs.
CONFIG_PATH = "pkg://conf"


def _unknown_component_message(argv: List[str]) -> str | None:
    """Check ``kind=name`` overrides against the registry, for a message naming the choices.

    Hydra would also fail on ``encoder=hsh``, but with a message about config files; this names
    the registry and the valid choices. Anything we cannot parse is left for Hydra to judge.
    """
    try:
        from hydra._internal.utils import get_args_parser
        from hydra.core.override_parser.overrides_parser import OverridesParser

        args, _ = get_args_parser().parse_known_args(argv)
        overrides = OverridesParser.create().parse_overrides(args.overrides)
    except Exception:
        return None
    for override in overrides:
        group = override.key_or_group.split("/")[-1]
        if group not in registry.KINDS or override.is_delete():
            continue
        values = list(override.sweep_string_iterator()) if override.is_sweep_override() \
            else [override.value()]
        for value in values:
            if isinstance(value, str) and value not in registry.names(group):
                return (f"{group} '{value}' is not registered; choices: "
                        f"{', '.join(registry.names(group))}")
    return None


def run_task(cfg: DictConfig) -> Any:
    """Run the configured task in Hydra's output dir; returns the sweeper's objectives, if any."""
    from hydra.core.hydra_config import HydraConfig

    report = load_plugins()  # again: joblib workers are fresh processes
    registry.check_finite(cfg)
    output_dir = Path(HydraConfig.get().runtime.output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    write_text(output_dir / "resolved_config.yaml", OmegaConf.to_yaml(cfg, resolve=True))
    write_json(output_dir / "versions.json", report.versions)
    task = registry.build("task", cfg.task, where="task")
    metrics = task.run(cfg, output_dir) or {}
    write_json(output_dir / "metrics.json", metrics)
    if not cfg.objectives:
        return None
    missing = [k for k in cfg.objectives if k not in metrics]
    if missing:
        raise RoundtableError(f"objectives {missing} are not metrics of task "
                              f"'{cfg.task.name}'; it reports: {', '.join(sorted(metrics))}")
    values = tuple(float(metrics[k]) for k in cfg.objectives)
    return values[0] if len(values) == 1 else values


@hydra.main(version_base="1.3", config_path=CONFIG_PATH, config_name="config")
def _hydra_entry(cfg: DictConfig) -> Any:
    try:
        return run_task(cfg)
    except RoundtableError as err:
        print(f"roundtable: error: {err}", file=sys.stderr)
        sys.exit(2)


def main() -> None:
    load_plugins()
    message = _unknown_component_message(sys.argv[1:])
    if message:
        print(f"roundtable: error: {message}", file=sys.stderr)
        sys.exit(2)
    _hydra_entry()


if __name__ == "__main__":
    main()
