"""Every ``python -m framework.run`` command in README.md and docs/*.md composes through Hydra
as written (issue 33: docs/live.md's ``export.signing_key=~/...`` was a lexer error): the
command line as the shell splits it, ``~`` expanded as ``framework/run.py`` expands it,
``<placeholders>`` filled in, a sweep's first value; a command that cannot parse or names a
key that does not exist fails here."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
#: flags that take a value, and flags that take none (Hydra's)
FLAG_VALUE = {"--cfg", "-c", "--package", "-p", "--config-name", "-cn", "--config-path",
              "-cp", "--config-dir", "-cd", "--info", "-i"}


def doc_commands():
    """``(where, argv)`` of each command: the file and line, the arguments after
    ``framework.run`` (continuation lines joined, comments dropped)."""
    found = []
    for path in DOCS:
        text = path.read_text()
        for block in re.finditer(r"```[^\n]*\n(.*?)```", text, re.S):
            first = text[:block.start(1)].count("\n") + 1
            lines = block.group(1).split("\n")
            k = 0
            while k < len(lines):
                start, line = k, lines[k]
                while line.rstrip().endswith("\\") and k + 1 < len(lines):
                    k += 1
                    line = line.rstrip()[:-1] + " " + lines[k]
                k += 1
                if "python -m framework.run" not in line:
                    continue
                filled = re.sub(r"<[^<>]*>", "x", line.split("python -m framework.run", 1)[1])
                argv = shlex.split(filled, comments=True)
                found.append((f"{path.relative_to(ROOT)}:{first + start}", argv))
    return found


def overrides_of(argv):
    """The overrides of a command line (flags dropped), ``~`` expanded as run.py does."""
    from framework.core.home import expand_overrides

    out, skip = [], False
    for arg in argv:
        if skip:
            skip = False
        elif arg in FLAG_VALUE:
            skip = True
        elif arg.startswith("-"):
            continue
        elif "=" in arg:
            out.append(arg)
    return expand_overrides(out)


def first_of_sweeps(overrides):
    """A sweep's first value for each swept key (the command's first job)."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    parsed = OverridesParser.create().parse_overrides(overrides)
    out = []
    for text, override in zip(overrides, parsed):
        if override.is_sweep_override():
            value = next(iter(override.sweep_string_iterator()))
            out.append(f"{override.get_key_element()}={value}")
        else:
            out.append(text)
    return out


def test_the_docs_have_commands():
    where = {w.split(":")[0] for w, _ in doc_commands()}
    assert {"README.md", "docs/live.md", "docs/stream.md"} <= where
    assert len(doc_commands()) >= 40


def test_every_documented_command_composes():
    from hydra import compose, initialize_config_module
    from hydra.core.global_hydra import GlobalHydra

    from framework.core import registry
    from framework.core.discovery import load_plugins

    load_plugins()
    failed, unavailable = [], []
    for where, argv in doc_commands():
        overrides = overrides_of(argv)
        try:
            overrides = first_of_sweeps(overrides)
            with initialize_config_module("conf", version_base="1.3"):
                repo = GlobalHydra.instance().config_loader().repository
                absent = [o for o in overrides if o.startswith("hydra/launcher=")
                          and not repo.config_exists(f"hydra/launcher/{o.split('=')[1]}")]
                absent += [o for o in overrides if o.startswith("encoder=")
                           and o.split("=")[1] not in registry.names("encoder")]
                if absent:  # a plugin the docs say to install first
                    unavailable.append(f"{where}: {absent}")
                    continue
                compose("config", overrides=overrides, return_hydra_config=True)
        except Exception as err:  # noqa: BLE001  (what Hydra raises varies: report them all)
            failed.append(f"{where}: {' '.join(argv)}: {type(err).__name__}: "
                          f"{str(err).splitlines()[0] if str(err) else ''}")
    assert failed == []
    assert len(unavailable) <= 2, unavailable  # the SLURM launcher, the example plugin


def test_a_home_path_is_expanded_and_a_bad_command_is_caught(tmp_path, monkeypatch):
    from framework.core.home import expand_config, expand_overrides
    from tests.conftest import compose

    monkeypatch.setenv("HOME", str(tmp_path))
    argv = overrides_of(shlex.split("task=export export.signing_key=~/.roundtable/me.key "
                                    "export.owner=\"Ada Lovelace\" 'bake.output=~/b.pt'"))
    cfg = compose(argv)
    assert cfg.export.signing_key == str(tmp_path / ".roundtable" / "me.key")
    assert cfg.bake.output == str(tmp_path / "b.pt") and cfg.export.owner == "Ada Lovelace"
    assert expand_overrides(["a=b", "c=~/x,~/y"]) == ["a=b", "c=~/x,~/y"]  # sweeps: Hydra's
    late = compose(["stream.source='~/clip.mp4'"])  # as a YAML file or a quote leaves it
    expand_config(late)
    assert late.stream.source == str(tmp_path / "clip.mp4")
    with pytest.raises(Exception):
        compose(overrides_of(["export.nonexistent_key=1"]))
