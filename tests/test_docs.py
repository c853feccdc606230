"""docs/architecture.md describes the code as it is: every file it names exists, and every
code name it quotes (`load_avatar`, `Renderer.path_report`) is defined or used in the code."""

import re
from pathlib import Path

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
