"""docs/config.md is the generated config reference (framework/core/config_reference.py): it is
what the dataclasses say now, and every key of the schema appears there with a description."""

import dataclasses
from pathlib import Path

from framework.core.config import RoundtableConfig
from framework.core.config_reference import (field_docs, keys, reference, stage_sections,
                                             top_level_keys)
from framework.core.config_reference import component_keys
from framework.core.discovery import load_plugins
from framework.tasks.inspect import DATA_SCHEMAS, shipped_components

DOC = Path(__file__).resolve().parents[1] / "docs" / "config.md"


def test_the_reference_is_generated_from_the_schema():
    load_plugins()
    assert DOC.read_text() == reference(DATA_SCHEMAS, shipped_components()), \
        "regenerate: python -m framework.run task=inspect task.reference=docs/config.md"


def test_every_key_is_documented():
    text = DOC.read_text()
    rows = top_level_keys() + [row for name, cls in stage_sections() for row in keys(name, cls)]
    shared = [f.name for f in dataclasses.fields(DATA_SCHEMAS[0][1])]
    rows += keys("data", DATA_SCHEMAS[0][1], ["name"])
    rows += [row for _, cls in DATA_SCHEMAS[1:] for row in keys("data", cls, shared)]
    load_plugins()
    components = [row for entry in shipped_components() for row in component_keys(entry)]
    assert len(rows) > 150 and len(components) > 150
    rows += components
    assert [key for key, _, _ in rows if f"| `{key}` |" not in text] == []
    assert [key for key, _, doc in rows if not doc] == []


def test_a_comment_documents_the_field_below_it_only():
    @dataclasses.dataclass
    class Example:
        #: the first
        #: (two lines)
        first: int = 1
        second: int = 2

    assert field_docs(Example) == {"first": "the first (two lines)"}
    assert "avatar" in field_docs(RoundtableConfig)
