"""docs/architecture.md describes the code as it is: every file it names exists, and every
code name it quotes (`load_avatar`, `Renderer.path_report`) is defined or used in the code."""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "architecture.md"


def named_paths(text: str):
    quoted = re.findall(r"`((?:framework|plugins|docs|tests|bench|conf|examples)/[\w./-]+)`", text)
    return set(quoted) | set(re.findall(r"\b((?:framework|plugins|tests|bench)/[\w/]+\.py)\b",
                                         text))


def quoted_names(text: str):
    """Code names in backticks (a dotted name, or a call): their last part, 4+ characters."""
    names = {m.split(".")[-1] for m in re.findall(r"`([A-Za-z_][\w.]*)(?:\(|`)", text)}
    return {n for n in names if len(n) >= 4}


def test_architecture_names_files_that_exist():
    assert sorted(p for p in named_paths(DOC.read_text()) if not (ROOT / p).exists()) == []


def test_architecture_quotes_names_the_code_has():
    code = "\n".join(p.read_text() for folder in ("framework", "plugins", "conf", "bench")
                     for p in (ROOT / folder).rglob("*") if p.suffix in (".py", ".yaml"))
    assert sorted(n for n in quoted_names(DOC.read_text()) if n not in code) == []


def test_the_checks_see_a_stale_name():
    stale = "the pipeline is still `framework/tasks/pipeline.py` `_old_helper()`"
    assert named_paths(stale) == {"framework/tasks/pipeline.py"}
    assert quoted_names(stale) == {"_old_helper"}


#: rules docs/architecture.md states, and the test that holds each
RULES = {
    "names no concrete plugin": ("tests.test_plugin_boundary", "test_framework_names_no_plugin"),
    "the default job's values are the dataclasses' defaults":
        ("tests.test_defaults", "test_the_default_job_is_the_schema_defaults"),
    "every config with values, component or stage section, checks them with":
        ("tests.test_defaults", "test_every_config_with_values_checks_them"),
}


@pytest.mark.parametrize("claim", RULES)
def test_architecture_states_rules_that_hold(claim):
    """Issue 31: the doc claimed these while the code broke them; now each claim is the
    sentence of a test that checks it."""
    import importlib

    assert claim in " ".join(DOC.read_text().split())
    module, test = RULES[claim]
    getattr(importlib.import_module(module), test)()


def paragraphs(text: str):
    """``(first line number, lines)`` of each paragraph or list item outside code blocks."""
    block, para, start = False, [], 0
    for number, line in enumerate(text.split("\n") + [""], 1):
        if line.startswith("```"):
            block, para = not block, []
            continue
        if block:
            continue
        if not line.strip() or re.match(r"(- |\d+\. )", line):
            if para:
                yield start, para
            para, start = ([line], number) if line.strip() else ([], number)
            continue
        if not para:
            start = number
        para.append(line)


def test_architecture_is_in_short_paragraphs():
    assert [n for n, p in paragraphs(DOC.read_text()) if len(p) > 12] == []


def test_readme_is_a_guide_and_the_log_is_dated_newest_first():
    readme = (ROOT / "README.md").read_text()
    assert len(readme.splitlines()) <= 350
    log = (ROOT / "docs" / "results.md").read_text()
    entries = re.split(r"^## (\d{4}-\d{2}-\d{2}) ", log, flags=re.M)[1:]
    dates = entries[::2]
    assert len(dates) >= 5 and dates == sorted(dates, reverse=True)
    assert [d for d, body in zip(dates, entries[1::2]) if "python" not in body] == []
