"""Entry point: ``python -m framework.run [task=<name>] [overrides]`` (also ``-m`` sweeps).

Plugins (built-in and third-party) are loaded *before* Hydra composes, so their schemas and
config directories take part in composition, ``--help`` and override checking.

In a sweep, a job's error does not end the sweep: it is printed as one line naming the job,
written to the job's ``error.txt``, and the jobs after it run; :class:`SweepSummary` lists the
failed jobs when the sweep ends and exits with code 2.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any, List

import hydra
from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf

from framework.core import registry
from framework.core.discovery import load_plugins
from framework.core.errors import ConfigError, Interrupted, RoundtableError
from framework.core.home import expand_config, expand_overrides
from framework.core.io import require_writable, write_json, write_text

#: Installed (and checked-out) configs; ``conf`` is shipped as a package for non-editable installs.
CONFIG_PATH = "pkg://conf"
#: the exit code after Ctrl-C (128 + SIGINT, as shells report it)
INTERRUPTED = 130
#: a sweep job's one-line error, in its output folder
JOB_ERROR = "error.txt"


def _parse_cli(argv: List[str]) -> Any:
    """Hydra's own parse of the command line (flags and overrides), or None if it fails; an
    override Hydra cannot parse is one line (its message is two, and a link)."""
    from hydra.errors import OverrideParseException

    try:
        from hydra._internal.utils import get_args_parser
        from hydra.core.override_parser.overrides_parser import OverridesParser

        args, _ = get_args_parser().parse_known_args(argv)
        return args, OverridesParser.create().parse_overrides(args.overrides)
    except OverrideParseException as err:
        raise ConfigError(f"override {err.override!r} cannot be parsed: "
                          f"{err.message.splitlines()[0]}") from None
    except Exception:
        return None


def _yaml_message(args: Any, overrides: List[Any]) -> str | None:
    """A YAML syntax error in the files a ``--config-dir`` run composes (the primary config,
    a ``group=name`` choice such as task=analyze's ``preset=recommended``), as one line naming
    the file, line and column: Hydra would print the parser's traceback."""
    import yaml

    root = Path(args.config_dir)
    files = [root / f"{args.config_name or 'config'}.yaml"]
    for override in overrides:
        if not override.is_delete() and isinstance(override.value(), str):
            files.append(root / override.key_or_group / f"{override.value()}.yaml")
    for path in files:
        if not path.is_file():
            continue
        try:
            yaml.safe_load(path.read_text(errors="replace"))
        except yaml.MarkedYAMLError as err:
            mark = err.problem_mark or err.context_mark
            where = f", line {mark.line + 1}, column {mark.column + 1}" if mark else ""
            return f"{path}{where}: not valid YAML ({err.problem or err.context})"
        except yaml.YAMLError as err:
            return f"{path}: not valid YAML ({str(err).splitlines()[0]})"
    return None


def _unknown_component_message(overrides: List[Any]) -> str | None:
    """Check ``kind=name`` overrides (sweeps included) against the registry.

    Hydra would also fail on ``encoder=hsh``, but with a message about config files; this names
    the registry and the valid choices.
    """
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


def _composition_message(overrides: List[str]) -> str | None:
    """Compose once up front so a misspelt key or a wrong type is reported as one line that
    names the key and, for unknown keys, the valid ones (Hydra's message names neither list);
    then check that the run folder can be written, before Hydra creates it and its log."""
    from hydra import compose, initialize_config_module
    from hydra.core.global_hydra import GlobalHydra
    from hydra.errors import HydraException
    from omegaconf.errors import ConfigAttributeError, ConfigKeyError, OmegaConfBaseException

    try:
        with initialize_config_module("conf", version_base="1.3"):
            cfg = compose("config", overrides=overrides, return_hydra_config=True)
            groups = GlobalHydra.instance().config_loader().repository
            message = _added_key_message(cfg, overrides, groups.group_exists)
            if message:
                return message
            run_dir = Path(cfg.hydra.run.dir)
    except (HydraException, OmegaConfBaseException) as err:
        cause = err.__cause__
        if isinstance(cause, (ConfigKeyError, ConfigAttributeError)) and \
                cause.parent_node is not None:
            schema = getattr(cause.object_type, "__qualname__", "config")
            moved = " (the avatar every task loads is the one top-level key avatar=<file>)" \
                if str(cause.full_key).endswith(".checkpoint") else ""
            return (f"unknown key '{cause.full_key}' in {schema}; valid keys: "
                    f"{', '.join(str(k) for k in cause.parent_node.keys() if k != 'hydra')}"
                    + moved)
        if isinstance(cause, OmegaConfBaseException) and cause.full_key:
            return f"{cause.full_key}: {str(cause.msg).splitlines()[0]}"
        return str(err).split("\nConfig search path")[0].strip()
    try:
        require_writable("hydra.run.dir", run_dir)
    except RoundtableError as err:
        return str(err)
    return None


def _added_key_message(cfg: DictConfig, overrides: List[str], is_group) -> str | None:
    """``+train.foo=1`` adds a key Hydra would otherwise refuse: refuse it the same way.

    Config groups (``+experiment=tradeoff``) and Hydra's own keys may still be added.
    """
    from hydra.core.override_parser.overrides_parser import OverridesParser

    for override in OverridesParser.create().parse_overrides(overrides):
        key = override.key_or_group
        if not (override.is_add() or override.is_force_add()) or key.startswith("hydra.") \
                or is_group(key):
            continue
        parent_key, _, name = key.rpartition(".")
        parent = OmegaConf.select(cfg, parent_key) if parent_key else cfg
        schema = OmegaConf.get_type(parent) if isinstance(parent, DictConfig) else None
        if schema is None or schema is dict:
            continue  # a plain mapping: adding to it is what + is for
        valid = [str(k) for k in parent.keys() if k not in (name, "hydra")]
        return (f"unknown key '{key}' in {schema.__qualname__}; valid keys: {', '.join(valid)}"
                f" (a leading + does not add keys to Roundtable's sections)")
    return None


def run_task(cfg: DictConfig) -> Any:
    """Run the configured task in Hydra's output dir; returns the sweeper's objectives, if any."""
    from hydra.core.hydra_config import HydraConfig

    from framework.core.config import check_seed, device_of
    from framework.core.memory import reset_peak_memory

    report = load_plugins()  # again: joblib workers are fresh processes
    expand_config(cfg)  # ~ in a path from a YAML file (the command line's: main())
    missing = sorted(OmegaConf.missing_keys(cfg))
    if missing:
        raise ConfigError(f"missing required value(s): {', '.join(missing)}; set them on the "
                          f"command line, e.g. {missing[0]}=...")
    registry.check_finite(cfg)
    check_seed(cfg.seed)
    device = device_of(cfg)
    output_dir = Path(HydraConfig.get().runtime.output_dir)
    task = registry.build("task", cfg.task, where="task")
    task.check(cfg, output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    write_text(output_dir / "resolved_config.yaml", OmegaConf.to_yaml(cfg, resolve=True))
    write_json(output_dir / "versions.json", report.versions)
    reset_peak_memory(device)  # this job's peak, not the sweep process's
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
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    try:
        return run_task(cfg)
    except KeyboardInterrupt:  # outside a task that says more (training names its checkpoint)
        print("roundtable: error: interrupted", file=sys.stderr)
        sys.exit(INTERRUPTED)
    except RoundtableError as err:
        hydra_cfg = HydraConfig.get()
        if hydra_cfg.mode != RunMode.MULTIRUN or isinstance(err, Interrupted):
            print(f"roundtable: error: {err}", file=sys.stderr)
            sys.exit(INTERRUPTED if isinstance(err, Interrupted) else 2)
        job = f"job {hydra_cfg.job.num} ({' '.join(hydra_cfg.overrides.task)})"
        print(f"roundtable: error: {job}: {err}", file=sys.stderr)
        write_text(Path(hydra_cfg.runtime.output_dir) / JOB_ERROR, f"{job}: {err}\n")
        # the next jobs run; a sweeper that reads objectives sees this one's as failed
        nan = tuple(float("nan") for _ in cfg.objectives)
        return None if not nan else nan[0] if len(nan) == 1 else nan


class SweepSummary(Callback):
    """When a sweep ends: the failed jobs (their ``error.txt``) in one line each, then exit
    code 2, so a sweep with a bad job does not look like a success. Configured in
    ``conf/config.yaml``; Hydra calls end-of-sweep callbacks last-configured first, so the
    report callbacks of the experiments run before this one exits."""

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        failed = sorted(Path(config.hydra.sweep.dir).rglob(JOB_ERROR))
        if not failed:
            return
        print(f"roundtable: sweep: {len(failed)} job(s) failed:", file=sys.stderr)
        for path in failed:
            print(f"  {path.read_text().strip()}", file=sys.stderr)
        sys.exit(2)


def main() -> None:
    sys.argv[1:] = expand_overrides(sys.argv[1:])  # ~ in a path: Hydra cannot parse it
    load_plugins()
    message = None
    try:
        parsed = _parse_cli(sys.argv[1:])
    except ConfigError as err:
        parsed, message = None, str(err)
    if parsed is not None:
        args, overrides = parsed
        message = _unknown_component_message(overrides)
        if message is None and args.config_dir:
            message = _yaml_message(args, overrides)
        plain_run = not (args.multirun or args.help or args.hydra_help or args.info
                         or args.shell_completion or args.cfg or args.config_path
                         or args.config_name or args.config_dir or args.experimental_rerun)
        if message is None and plain_run:
            message = _composition_message(args.overrides)
    if message:
        print(f"roundtable: error: {message}", file=sys.stderr)
        sys.exit(2)
    _hydra_entry()


if __name__ == "__main__":
    main()
