"""Every config key a message names exists: a one-line error or hint that tells a user to set
``section.key=...`` must name a key the config composes (a renamed option otherwise leaves
messages pointing at nothing, as ``backend=onnx onnx_model=...`` once did)."""

import ast
import dataclasses
import re
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from framework.core import registry
from tests.conftest import compose

ROOT = Path(__file__).resolve().parents[1]
#: the stage sections (typed in RoundtableConfig) and the component slots (typed per option)
SECTIONS = ["train", "evaluate", "render", "stream", "view", "serve", "export", "bake",
            "inference", "bench"]
KINDS = list(registry.KINDS) + ["data"]
#: ``section.key`` not inside a longer dotted name or path, nor a file name (``stream.mp4``)
KEY = re.compile(r"(?<![\w./@-])(%s)\.(?!(?:json|mp4|png|csv|md|yaml|pt|npz|onnx)\b)"
                 r"([a-z_][a-z0-9_]*)\b" % "|".join(SECTIONS + KINDS))


def is_message(call: ast.Call) -> bool:
    """A call that shows its text to a user: an error raised, ``print``, a warning."""
    func = call.func
    name = func.id if isinstance(func, ast.Name) else \
        func.attr if isinstance(func, ast.Attribute) else ""
    return name == "print" or name == "warn" or name.endswith(("Error", "Exception"))


def message_strings(path: Path):
    """``(line, text)`` of the string literals (f-strings' literal parts too) inside the
    messages of ``path``."""
    for call in ast.walk(ast.parse(path.read_text())):
        if isinstance(call, ast.Call) and is_message(call):
            for arg in [*call.args, *(k.value for k in call.keywords)]:
                for node in ast.walk(arg):
                    if isinstance(node, ast.Constant) and isinstance(node.value, str):
                        yield node.lineno, node.value


def mentioned_keys():
    found = {}
    for folder in ("framework", "plugins"):
        for path in sorted((ROOT / folder).rglob("*.py")):
            for line, text in message_strings(path):
                for section, key in KEY.findall(text):
                    found.setdefault((section, key), f"{path.relative_to(ROOT)}:{line}")
    return found


def option_fields(kind: str):
    """The keys some registered option of ``kind`` (or data source) declares."""
    from framework.core.discovery import load_plugins
    from framework.data.schema import DataConfig

    load_plugins()
    if kind == "data":
        import framework.data.synthetic  # noqa: F401  (registers the data schemas)
        import framework.data.video  # noqa: F401

        classes = [DataConfig, *_subclasses(DataConfig)]
    else:
        classes = [entry.config_cls for entry in registry.entries(kind)]
    return {f.name for cls in classes for f in dataclasses.fields(cls)}


def _subclasses(cls):
    for sub in cls.__subclasses__():
        yield sub
        yield from _subclasses(sub)


@pytest.fixture(scope="module")
def composed():
    """The default job's config, composed (the stage sections with every key)."""
    return OmegaConf.to_container(compose(), resolve=False)


def test_messages_name_keys_that_exist(composed):
    keys = mentioned_keys()
    assert len(keys) > 20  # the scan sees the messages
    missing = []
    for (section, key), where in sorted(keys.items()):
        if section in KINDS:
            ok = key in option_fields(section)
        else:
            ok = key in composed[section]
        if not ok:
            missing.append(f"{where}: {section}.{key}")
    assert missing == []


def test_a_message_naming_a_missing_key_is_found(tmp_path, monkeypatch):
    """The scan is not vacuous: an old message's ``inference.onnx_path`` is reported."""
    import tests.test_message_keys as this

    (tmp_path / "framework").mkdir()
    (tmp_path / "plugins").mkdir()
    (tmp_path / "framework" / "old.py").write_text(
        'def f():\n    """Docstrings may say inference.anything."""\n'
        '    raise ValueError(f"use inference.onnx_path={1}")\n')
    monkeypatch.setattr(this, "ROOT", tmp_path)
    assert this.mentioned_keys() == {("inference", "onnx_path"): "framework/old.py:3"}
