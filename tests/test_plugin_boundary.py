"""Plugins export themselves (docs/architecture.md, "Plugins"): ``framework/`` branches on a
component's declared contract, never on which plugin it is. Read with ``ast``: no module of
``framework/`` imports ``plugins``, names a plugin's class, or uses a plugin's registry name as a
choice (a ``{"name": ...}`` literal, a comparison, an argument of ``registry.build``/``get``);
the registry and the config defaults are where names live."""

import ast
from pathlib import Path

from framework.core import registry
from framework.core.discovery import load_plugins

ROOT = Path(__file__).resolve().parents[1]

#: modules that may name plugins, and why
ALLOWED = {
    "framework/core/registry.py": "the registry",
    "framework/core/config.py": "the config defaults",
}


def plugin_names():
    """``(class names, registry names)`` of every component a plugin package registers."""
    load_plugins()
    entries = [e for kind in registry.KINDS for e in registry.entries(kind)
               if not e.provider.startswith("framework.")]
    return {e.cls.__name__ for e in entries}, {e.name for e in entries}


def _literals(node):
    return [n.value for n in ast.walk(node) if isinstance(n, ast.Constant)
            and isinstance(n.value, str)]


def _is_lookup(call: ast.Call) -> bool:
    f = call.func
    name = f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else ""
    return name in ("build", "get") and bool(call.args) and isinstance(call.args[0], ast.Constant) \
        and call.args[0].value in registry.KINDS


def naming(source: str, classes, names):
    """``(line, what)`` of each place ``source`` names a plugin."""
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] == "plugins" \
                or isinstance(node, ast.Import) and any(a.name.split(".")[0] == "plugins"
                                                        for a in node.names):
            yield node.lineno, "imports plugins"
        ident = node.id if isinstance(node, ast.Name) else \
            node.attr if isinstance(node, ast.Attribute) else \
            node.value if isinstance(node, ast.Constant) and isinstance(node.value, str) else None
        if ident in classes:
            yield node.lineno, ident
        chosen = []
        if isinstance(node, ast.Dict):
            chosen = [v.value for k, v in zip(node.keys, node.values)
                      if isinstance(k, ast.Constant) and k.value == "name"
                      and isinstance(v, ast.Constant)]
        elif isinstance(node, ast.Compare):
            chosen = [v for side in [node.left, *node.comparators]
                      for v in _literals(side) if not isinstance(side, ast.Call)]
        elif isinstance(node, ast.Call) and _is_lookup(node):
            chosen = [v for arg in node.args[1:] + [k.value for k in node.keywords
                                                    if k.arg != "where"]
                      for v in _literals(arg)]
        yield from ((node.lineno, repr(v)) for v in chosen if v in names)


def test_framework_names_no_plugin():
    classes, names = plugin_names()
    found = [f"{path.relative_to(ROOT)}:{line} names {what}"
             for path in sorted((ROOT / "framework").rglob("*.py"))
             if str(path.relative_to(ROOT)) not in ALLOWED
             for line, what in naming(path.read_text(), classes, names)]
    assert found == []


def test_the_check_sees_each_way_of_naming_a_plugin():
    """Not vacuous: each pattern the issue found is reported."""
    classes, names = plugin_names()
    source = ("from plugins.encoders.hash import HashEncoder\n"
              "if cfg.encoder.name == 'hash': pass\n"
              "registry.build('pose', cfg.get('pose') or 'threedmm')\n"
              "registry.build('pose', {'name': 'landmark'})\n"
              "if type(d).__name__ != 'DualQuaternionGridDeformer': pass\n")
    lines = sorted({line for line, _ in naming(source, classes, names)})
    assert lines == [1, 2, 3, 4, 5]
    assert list(naming("registry.build('task', {'name': 'preprocess'})\n"
                       "x = {'pose': 1}\n", classes, names)) == []
