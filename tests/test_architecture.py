"""The layout's rules, checked on the source: no import cycle (lazy imports too), no private names across
subpackages, nothing imports the package root, and the import-linter layer contract holds."""

from __future__ import annotations

import ast
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"
PKG = SRC / "dualmpc"


def _module_name(path: Path) -> str:
    rel = path.relative_to(SRC).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


MODULES = {_module_name(p): p for p in PKG.rglob("*.py")}


def _imports(name: str, path: Path) -> list[tuple[str, list[str], int]]:
    """(imported module, imported names, line) for every import statement, at any depth (lazy ones too)."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(alias.name, [], node.lineno) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")
                anchor = anchor[: len(anchor) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            out.append((base, [a.name for a in node.names], node.lineno))
    return out


def _graph() -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {m: set() for m in MODULES}
    for name, path in MODULES.items():
        for module, names, _ in _imports(name, path):
            if not module.startswith("dualmpc"):
                continue
            targets = {module} | {f"{module}.{n}" for n in names if f"{module}.{n}" in MODULES}
            graph[name] |= {t for t in targets if t in MODULES and t != name}
    return graph


def test_no_import_cycle():
    graph = _graph()
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph[node]):
            if nxt == "dualmpc":
                continue  # checked below: nothing imports the root
            if state.get(nxt) == 1:
                cycle = [*stack[stack.index(nxt) :], nxt]
                pytest.fail("import cycle: " + " -> ".join(cycle))
            if nxt not in state:
                visit(nxt)
        stack.pop()
        state[node] = 2

    for node in sorted(graph):
        if node not in state and node != "dualmpc":
            visit(node)
    assert len(graph) > 40  # the walk saw the whole package


def test_nothing_imports_the_package_root():
    # the root re-exports the API; a module importing it would import everything above itself
    offenders = [
        f"{name}:{line}"
        for name, path in MODULES.items()
        if name not in ("dualmpc", "dualmpc.__main__")
        for module, names, line in _imports(name, path)
        if module == "dualmpc" and not all(f"dualmpc.{n}" in MODULES for n in names)  # submodules are fine
    ]
    assert not offenders, offenders


def _subpackage(module: str) -> str:
    parts = module.split(".")
    return ".".join(parts[:2])


def test_no_private_names_across_subpackages():
    offenders = []
    for name, path in MODULES.items():
        for module, names, line in _imports(name, path):
            if not module.startswith("dualmpc.") or _subpackage(module) == _subpackage(name):
                continue
            private = [
                n for n in names if n.startswith("_") and not n.startswith("__") and f"{module}.{n}" not in MODULES
            ]
            if private:
                offenders.append(f"{name}:{line} imports {private} from {module}")
    assert not offenders, "\n".join(offenders)


def test_the_checks_see_a_planted_cycle_and_private_import(tmp_path, monkeypatch):
    # the walk is not vacuous: a cycle and a private cross-subpackage import planted in copies are found
    a = tmp_path / "dualmpc" / "qp"
    a.mkdir(parents=True)
    (tmp_path / "dualmpc" / "__init__.py").write_text("")
    (a / "__init__.py").write_text("")
    (a / "one.py").write_text("from dualmpc.qp.two import f\n")
    (a / "two.py").write_text("def f():\n    from dualmpc.qp.one import g\n")
    (tmp_path / "dualmpc" / "model").mkdir()
    (tmp_path / "dualmpc" / "model" / "__init__.py").write_text("")
    (tmp_path / "dualmpc" / "model" / "m.py").write_text("from dualmpc.qp.one import _hidden\n")
    monkeypatch.setattr(sys.modules[__name__], "SRC", tmp_path)
    monkeypatch.setattr(
        sys.modules[__name__], "MODULES", {_module_name(p): p for p in (tmp_path / "dualmpc").rglob("*.py")}
    )
    graph = _graph()
    assert "dualmpc.qp.one" in graph["dualmpc.qp.two"] and "dualmpc.qp.two" in graph["dualmpc.qp.one"]
    with pytest.raises(AssertionError, match="_hidden"):
        test_no_private_names_across_subpackages()


# the environment's own script (beside this interpreter) first: an unactivated venv has it off PATH
LINT_IMPORTS = next(
    (str(p) for p in (Path(sys.executable).parent / "lint-imports",) if p.exists()), shutil.which("lint-imports")
)


@pytest.mark.skipif(LINT_IMPORTS is None, reason="import-linter is in the test extra")
def test_import_linter_contracts_are_kept():
    assert LINT_IMPORTS is not None
    done = subprocess.run([LINT_IMPORTS], capture_output=True, text=True, cwd=SRC.parent, timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "2 kept, 0 broken" in done.stdout
