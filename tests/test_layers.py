"""The layers (experiments -> agents -> inspect_env -> detector -> assets): imports point down.

Every module of the packages is parsed with :mod:`ast` (imports inside functions count too):
no package imports a layer above it, no module imports another module's underscore-private
names, and the import graph among our modules has no cycle.
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("assets", "detector", "inspect_env", "agents", "experiments")
"""Our top-level packages, lowest layer first."""
FORBIDDEN = {
    "assets": {"detector", "inspect_env", "agents", "experiments"},
    "detector": {"inspect_env", "agents", "experiments"},
    "inspect_env": {"agents", "experiments"},
    "agents": {"experiments"},
    "experiments": set(),
}
"""What each layer must not import."""


@dataclass(frozen=True)
class Import:
    """One imported name: ``module`` (absolute, dotted) and the ``name`` taken from it."""

    source: str
    module: str
    name: str | None
    line: int


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _resolve(source: str, is_package: bool, node: ast.ImportFrom) -> str:
    if not node.level:
        return node.module or ""
    base = source.split(".")
    base = base if is_package else base[:-1]
    base = base[: len(base) - node.level + 1]
    return ".".join([*base, node.module] if node.module else base)


def imports_of(path: Path) -> list[Import]:
    """Every import statement of one file, at any depth."""
    source = module_name(path)
    tree = ast.parse(path.read_text(), filename=str(path))
    out: list[Import] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [Import(source, alias.name, None, node.lineno) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            module = _resolve(source, path.name == "__init__.py", node)
            out += [Import(source, module, alias.name, node.lineno) for alias in node.names]
    return out


def package_files(package: str) -> list[Path]:
    return sorted((ROOT / package).rglob("*.py"))


ALL_FILES = [path for package in PACKAGES for path in package_files(package)]
OUR_MODULES = {module_name(path) for path in ALL_FILES}


def _ours(module: str) -> bool:
    return module.split(".")[0] in PACKAGES


def _target(imp: Import) -> str:
    """The module an import loads: ``from a import b`` loads ``a.b`` where that is a module."""
    if imp.name is not None and f"{imp.module}.{imp.name}" in OUR_MODULES:
        return f"{imp.module}.{imp.name}"
    return imp.module


def test_the_parser_sees_the_packages():
    # a layer test that parses nothing passes vacuously
    assert {"detector.model", "inspect_env.env.environment", "agents.episode"} <= OUR_MODULES
    edges = {(imp.source, _target(imp)) for path in ALL_FILES for imp in imports_of(path)}
    assert ("inspect_env.env.environment", "inspect_env.env.task") in edges


@pytest.mark.parametrize("package", PACKAGES)
def test_imports_point_down(package):
    bad = [
        f"{imp.source}:{imp.line} imports {imp.module}"
        for path in package_files(package)
        for imp in imports_of(path)
        if imp.module.split(".")[0] in FORBIDDEN[package]
    ]
    assert not bad, "a layer imports one above it:\n" + "\n".join(bad)


def test_no_package_imports_experiments():
    bad = [
        f"{imp.source}:{imp.line}"
        for package in PACKAGES
        if package != "experiments"
        for path in package_files(package)
        for imp in imports_of(path)
        if imp.module.split(".")[0] == "experiments"
    ]
    assert not bad


def test_no_private_names_cross_modules():
    bad = []
    for path in ALL_FILES:
        for imp in imports_of(path):
            if not _ours(imp.module) or imp.module == imp.source:
                continue
            private_module = any(
                part.startswith("_") and not part.startswith("__") for part in imp.module.split(".")
            )
            private_name = imp.name is not None and imp.name.startswith("_")
            if private_module or private_name:
                bad.append(f"{imp.source}:{imp.line} imports {imp.module}.{imp.name or ''}")
    assert not bad, "private names imported across modules:\n" + "\n".join(bad)


def import_graph() -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {module: set() for module in OUR_MODULES}
    for path in ALL_FILES:
        for imp in imports_of(path):
            target = _target(imp)
            if target in OUR_MODULES and target != imp.source:
                graph[imp.source].add(target)
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of ``graph`` as a list of nodes (first == last), or None for a DAG.

    A package's ``__init__`` importing its own submodules is how a package re-exports, not a
    cycle: edges from a package to modules inside it are left out.
    """
    state: dict[str, int] = {}  # 1 on the stack, 2 done
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph[node]):
            if nxt.startswith(node + "."):
                continue
            if state.get(nxt) == 1:
                return [*stack[stack.index(nxt) :], nxt]
            if nxt not in state and (cycle := visit(nxt)):
                return cycle
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (cycle := visit(node)):
            return cycle
    return None


def test_find_cycle_finds_one():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": set()}) is None
    assert find_cycle({"p": {"p.x"}, "p.x": set()}) is None


def test_no_import_cycle():
    cycle = find_cycle(import_graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle or [])


def _foreign_private_attributes(path: Path) -> list[str]:
    """Reads ``obj._name`` of another object's private attribute (not of ``self``, ``cls``,
    ``super()``)."""
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if not isinstance(node, ast.Attribute) or not node.attr.startswith("_"):
            continue
        if node.attr.startswith("__"):
            continue
        owner = node.value
        if isinstance(owner, ast.Name) and owner.id in ("self", "cls"):
            continue
        if isinstance(owner, ast.Call) and getattr(owner.func, "id", None) == "super":
            continue
        out.append(f"{path.name}:{node.lineno} reads {ast.unparse(node)}")
    return out


def test_agents_read_no_private_attribute():
    # agents use the env's public API only (docs/environment.md, "Public API for planners")
    bad = [hit for path in package_files("agents") for hit in _foreign_private_attributes(path)]
    assert not bad, "\n".join(bad)


def test_private_attribute_check_sees_one(tmp_path):
    probe = tmp_path / "probe.py"
    probe.write_text("def f(env):\n    return env.unwrapped._found, self._ok\n")
    hits = _foreign_private_attributes(probe.resolve())
    assert len(hits) == 1 and "env.unwrapped._found" in hits[0]
