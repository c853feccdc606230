"""The import layering of the package (docs/architecture.md, "Layout"): every module imports
only from its own folder or from a layer below it, read with ``ast`` (imports inside functions
included), so a library never reaches up into a task and there is no cycle between folders."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: lowest first; folders in one tuple are one layer and do not import each other
LAYERS = (("core",), ("geometry",), ("data", "kernels"), ("rendering",),
          ("plugins", "training", "inference"), ("tasks",), ("run",), ("bench",))
LEVEL = {group: level for level, groups in enumerate(LAYERS) for group in groups}


def group_of(module: str):
    """The layer group of a dotted module name inside the project, else None."""
    parts = module.split(".")
    if parts[0] == "framework":
        return parts[1] if len(parts) > 1 and parts[1] in LEVEL else None
    return parts[0] if parts[0] in ("plugins", "bench") else None


def imported_modules(path: Path):
    """``(line, module)`` of every absolute import in ``path``; ``from a import b`` yields
    ``a`` and ``a.b`` (``b`` may be a module)."""
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            yield from ((node.lineno, alias.name) for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            yield node.lineno, node.module
            yield from ((node.lineno, f"{node.module}.{alias.name}") for alias in node.names)


def project_files():
    for folder in ("framework", "plugins", "bench"):
        yield from sorted((ROOT / folder).rglob("*.py"))


def offending_imports():
    for path in project_files():
        rel = path.relative_to(ROOT)
        mine = group_of(".".join(rel.with_suffix("").parts))
        for line, module in imported_modules(path):
            theirs = group_of(module)
            if mine is None or theirs is None or theirs == mine:
                continue
            if LEVEL[theirs] >= LEVEL[mine]:
                yield f"{rel}:{line} ({mine}) imports {module} ({theirs})"


def test_every_module_is_in_a_layer():
    """A new folder (or top-level module) of ``framework/`` must be placed in LAYERS (and in
    docs/architecture.md)."""
    names = {p.stem for p in (ROOT / "framework").iterdir()
             if (p / "__init__.py").exists() or p.suffix == ".py"}
    assert names - set(LEVEL) == {"__init__"}


def test_no_import_runs_up_the_layers():
    assert list(offending_imports()) == []


@pytest.mark.parametrize("module, expected", [
    ("framework.core.config", "core"), ("framework.tasks.bench", "tasks"),
    ("plugins.pose.landmark", "plugins"), ("bench.realtime", "bench"), ("numpy", None),
    ("framework", None)])
def test_groups(module, expected):
    assert group_of(module) == expected


def test_the_check_sees_an_upward_import(tmp_path, monkeypatch):
    """The check is not vacuous: a core module importing a task is reported."""
    import tests.test_layers as layers

    fake = tmp_path / "framework" / "core" / "bad.py"
    fake.parent.mkdir(parents=True)
    fake.write_text("def f():\n    from framework.tasks.stream import stream\n")
    monkeypatch.setattr(layers, "ROOT", tmp_path)
    for folder in ("plugins", "bench"):
        (tmp_path / folder).mkdir()
    assert list(layers.offending_imports())[0] == \
        "framework/core/bad.py:2 (core) imports framework.tasks.stream (tasks)"


def test_no_import_cycle_between_modules():
    """No two modules import each other, even through others or from inside a function."""
    files = {".".join(p.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__"): p
             for p in project_files() if p.parts[len(ROOT.parts)] != "bench"}
    graph = {module: {m for _, m in imported_modules(path) if m in files and m != module}
             for module, path in files.items()}
    done, path = set(), []

    def visit(module):
        if module in path:
            raise AssertionError(" -> ".join(path[path.index(module):] + [module]))
        if module in done:
            return
        path.append(module)
        for other in sorted(graph[module]):
            visit(other)
        path.pop()
        done.add(module)

    for module in sorted(graph):
        visit(module)


def test_no_module_imports_another_modules_private_name():
    """A leading underscore is a module's own (issue 31: face_prior imported
    raycast._intersector); what another module needs is public."""
    private = [f"{path.relative_to(ROOT)}:{line} imports {module}"
               for path in project_files() for line, module in imported_modules(path)
               if group_of(module) is not None and module.rsplit(".", 1)[-1].startswith("_")
               and not module.rsplit(".", 1)[-1].startswith("__")]
    assert private == []
