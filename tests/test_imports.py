"""The package's layering: no two of respfit's modules import each other, directly or
through others, counting imports deferred into functions (a deferred import still ties
the two modules together)."""

from __future__ import annotations

import ast
import graphlib
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "respfit"


def _modules() -> dict[str, Path]:
    out = {}
    for path in PACKAGE.rglob("*.py"):
        parts = ("respfit",) + path.relative_to(PACKAGE).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def _resolve(name: str, modules) -> str | None:
    while name and name not in modules:
        name = name.rpartition(".")[0]
    return name or None


def import_graph() -> dict[str, set[str]]:
    """Module -> the respfit modules it imports (anywhere in its source). A package's
    own submodules and its parent package are left out (importing ``respfit.x.y``
    runs ``respfit.x/__init__`` first, which is not a circle of the code's making)."""
    modules = _modules()
    graph: dict[str, set[str]] = {m: set() for m in modules}
    for module, path in modules.items():
        package = module if path.name == "__init__.py" else module.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")[: len(package.split(".")) - node.level + 1]
                    prefix = ".".join(base + ([node.module] if node.module else []))
                else:
                    prefix = node.module or ""
                targets = [prefix] + [f"{prefix}.{a.name}" for a in node.names]
            else:
                continue
            for target in targets:
                if not target.startswith("respfit"):
                    continue
                found = _resolve(target, modules)
                if found and found != module and not module.startswith(found + ".") \
                        and found != module.rpartition(".")[0]:
                    graph[module].add(found)
    return graph


def test_no_import_circle_among_respfits_modules():
    try:
        order = list(graphlib.TopologicalSorter(import_graph()).static_order())
    except graphlib.CycleError as exc:
        raise AssertionError(f"modules import each other in a circle: {' -> '.join(exc.args[1])}") from None
    assert "respfit.problem" in order and "respfit._jit" in order


def test_the_cycle_check_sees_a_circle(tmp_path, monkeypatch):
    # the check itself: two modules that import each other (one deferred) are a circle
    pkg = tmp_path / "respfit"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from . import b\n")
    (pkg / "b.py").write_text("def f():\n    from .a import x\n")
    monkeypatch.setattr(__import__(__name__), "PACKAGE", pkg)
    graph = import_graph()
    assert graph["respfit.a"] == {"respfit.b"} and graph["respfit.b"] == {"respfit.a"}


def test_the_jit_module_knows_only_numba():
    # the kernel decorator and its cache: importing nothing else of respfit
    assert import_graph()["respfit._jit"] == set()
