"""The config reference (``docs/config.md``): every key of the schema with its default and the
``#:`` comment above it in the dataclass, so the reference cannot drift from the code
(``tests/test_config_reference.py`` compares the file with what this writes).

``python -m framework.run task=inspect task.reference=docs/config.md`` regenerates it.
"""

from __future__ import annotations

import dataclasses
import inspect
import re
import typing
from typing import Dict, List, Sequence, Tuple

from framework.core.config import RoundtableConfig

_FIELD = re.compile(r"(\w+)\s*:")


def field_docs(cls: type) -> Dict[str, str]:
    """Field name -> the ``#:`` comment lines directly above it in ``cls``'s source (joined)."""
    docs: Dict[str, str] = {}
    pending: List[str] = []
    for line in inspect.getsource(cls).splitlines()[1:]:
        text = line.strip()
        if text.startswith("#:"):
            pending.append(text[2:].strip())
            continue
        match = _FIELD.match(text)
        if match and pending:
            docs[match.group(1)] = " ".join(pending)
        pending = []
    return docs


def stage_sections() -> List[Tuple[str, type]]:
    """``(key, dataclass)`` of every typed section of the top-level schema (``train``, ...)."""
    hints = typing.get_type_hints(RoundtableConfig)
    return [(f.name, hints[f.name]) for f in dataclasses.fields(RoundtableConfig)
            if dataclasses.is_dataclass(hints[f.name])]


def keys(prefix: str, cls: type, skip: Sequence[str] = ()) -> List[Tuple[str, str, str]]:
    """``(key, default, doc)`` of ``cls``'s fields but ``skip`` (``prefix.`` before each); an
    inherited field's comment is its base class's."""
    docs = {k: v for base in reversed(cls.__mro__) if dataclasses.is_dataclass(base)
            for k, v in field_docs(base).items()}
    return [(f"{prefix}.{f.name}" if prefix else f.name,
             repr(f.default if f.default is not dataclasses.MISSING else f.default_factory()),
             docs.get(f.name, "")) for f in dataclasses.fields(cls) if f.name not in skip]


def _section(title: str, cls: type, rows: Sequence[Tuple[str, str, str]]) -> List[str]:
    doc = (cls.__doc__ or "").strip().split("\n\n")[0].replace("\n", " ")
    return ["", f"## {title}", "", _markdown(doc), "", "| key | default | what |",
            "| --- | --- | --- |", *(f"| `{key}` | `{default}` | {_markdown(doc)} |"
                                    for key, default, doc in rows)]


def _markdown(text: str) -> str:
    """A docstring's reST literals as markdown code, table-safe."""
    return text.replace("``", "`").replace("|", "/")


def top_level_keys() -> List[Tuple[str, str, str]]:
    """The run-wide keys (``seed``, ``device``, ...): not a stage section, not a component slot."""
    typed = [name for name, _ in stage_sections()]
    slots = [f.name for f in dataclasses.fields(RoundtableConfig) if f.type == "Any"]
    return keys("", RoundtableConfig, typed + slots)


def component_keys(entry) -> List[Tuple[str, str, str]]:
    """A registered component's own keys (``<kind>.<key>``, its ``name`` left out)."""
    return keys(entry.kind, entry.config_cls, ["name"])


def reference(data_schemas: Sequence[Tuple[str, type]], components: Sequence = ()) -> str:
    """The whole reference: top-level keys, each stage section, the data sources
    (``data_schemas``: ``(option, dataclass)``, the shared base first), then each registered
    component's own keys (``components``: registry entries, e.g. the shipped plugins')."""
    lines = ["# Config reference", "",
             "Every key of the schema, its default and what it does, generated from the "
             "dataclasses' `#:` comments by `framework/core/config_reference.py` (regenerate: "
             "`python -m framework.run task=inspect task.reference=docs/config.md`). A "
             "component's own options (`encoder.*`, `deformer.*`, ...) follow the stages, one section "
             "per shipped plugin (its `Config`).",
             *_section("Top level", RoundtableConfig, top_level_keys())]
    for name, cls in stage_sections():
        lines += _section(f"`{name}`", cls, keys(name, cls))
    base = data_schemas[0][1]
    shared = [f.name for f in dataclasses.fields(base)]
    lines += _section("`data` (every source)", base, keys("data", base, ["name"]))
    for name, cls in data_schemas[1:]:
        lines += _section(f"`data={name}`", cls, keys("data", cls, shared))
    for entry in components:
        rows = component_keys(entry)
        if rows:
            lines += _section(f"`{entry.kind}={entry.name}`", entry.cls, rows)
    return "\n".join(lines) + "\n"
