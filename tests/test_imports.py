"""The package's import graph has no cycle.

Parsed, not imported: every ``import`` and ``from … import`` statement of every module
of ``bullet_cbf``, at module level *and* inside functions (a lazy import that closes a
loop is still a loop: it only moves the failure to the first call), counts as an edge;
imports under ``if TYPE_CHECKING:`` do not (they never run).  ``from a.b import c`` is an
edge to the module ``a.b.c`` when there is one, else to ``a.b``.

A package's ``__init__`` importing its own modules (to re-export their public names) is
not an edge: Python runs a package's ``__init__`` before any of its modules, so the
hazard is the other direction, a module importing the facade of the package it lives
in, which :func:`test_no_module_imports_its_own_package` forbids (but for a package's
``__main__``, which ``python -m`` runs after the package's ``__init__``).  The root package is
the exception there: its ``__init__`` imports only ``bullet_cbf.envs``, which imports
nothing of the simulator at import time, so ``from bullet_cbf import import_pybullet``
always finds the root complete.
"""

from __future__ import annotations

import ast
from collections import deque
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent.parent / "bullet_cbf"


def modules() -> dict[str, Path]:
    """Dotted module name → file, for every module of the package."""
    out = {}
    for f in sorted(PACKAGE.rglob("*.py")):
        parts = f.relative_to(PACKAGE.parent).with_suffix("").parts
        out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = f
    return out


def _type_checking(node: ast.If) -> bool:
    return "TYPE_CHECKING" in ast.unparse(node.test)


def imports(name: str, path: Path, known: dict[str, Path]) -> set[str]:
    """The modules of the package that module ``name`` imports (see the module doc)."""
    package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
    found: set[str] = set()

    def visit(node: ast.AST) -> None:
        if isinstance(node, ast.If) and _type_checking(node):
            for child in node.orelse:
                visit(child)
            return
        if isinstance(node, ast.ImportFrom):
            base = package[: len(package) - node.level + 1] if node.level else []
            module = ".".join(base + ([node.module] if node.module else []))
            for alias in node.names:
                sub = f"{module}.{alias.name}"
                found.add(sub if sub in known else module)
        elif isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(ast.parse(path.read_text()))
    own = name + "." if path.name == "__init__.py" else None
    return {m for m in found if m in known and m != name and not (own and m.startswith(own))}


def graph() -> dict[str, set[str]]:
    known = modules()
    return {name: imports(name, path, known) for name, path in known.items()}


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """One cycle through each strongly connected component that has one (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found: list[list[str]] = []

    def connect(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in sorted(edges[v]):
            if w not in index:
                connect(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(_cycle_in(sorted(component), edges))

    for v in sorted(edges):
        if v not in index:
            connect(v)
    return found


def _cycle_in(component: list[str], edges: dict[str, set[str]]) -> list[str]:
    """The shortest cycle through the first module of a strongly connected component."""
    start, inside = component[0], set(component)
    parent: dict[str, str | None] = {start: None}
    queue = deque([start])
    while queue:
        v = queue.popleft()
        for w in sorted(edges[v] & inside):
            if w == start:
                path = [v]
                while parent[path[-1]] is not None:
                    path.append(parent[path[-1]])
                return [*reversed(path), start]
            if w not in parent:
                parent[w] = v
                queue.append(w)
    raise AssertionError(f"no cycle in {component}")  # pragma: no cover


def test_the_parser_sees_lazy_imports_and_skips_type_checking_ones(tmp_path: Path) -> None:
    known = {"pkg.a": Path(), "pkg.b": Path(), "pkg.c": Path(), "pkg.d": Path()}
    path = tmp_path / "a.py"
    path.write_text(
        "from typing import TYPE_CHECKING\n"
        "if TYPE_CHECKING:\n    from pkg import b\nelse:\n    import pkg.d\n"
        "def f():\n    from pkg.c import x\n"
    )
    assert imports("pkg.a", path, known) == {"pkg.c", "pkg.d"}


def test_cycles_are_found() -> None:
    edges = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert cycles(edges) == [["a", "b", "c", "a"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycle_between_modules_of_the_package() -> None:
    assert cycles(graph()) == []


def test_no_module_imports_its_own_package() -> None:
    edges = graph()
    wrong = [
        f"{m} imports {p}"
        for m, targets in edges.items()
        for p in targets
        if p != "bullet_cbf" and m.startswith(p + ".") and not m.endswith(".__main__")
    ]
    assert wrong == []


def test_every_module_imports() -> None:
    """Every module of the package imports, in a fresh interpreter (no module looks
    complete because this process imported its dependencies already); a module of an
    optional extra that is not installed says so (``pip install 'bullet-cbf[...]'``)."""
    import subprocess
    import sys

    code = (
        "import importlib, sys\n"
        "for m in sys.argv[1:]:\n"
        "    try:\n"
        "        importlib.import_module(m)\n"
        "    except ImportError as exc:\n"
        '        if "pip install \'bullet-cbf[" not in str(exc):\n'
        "            raise\n"
    )
    names = sorted(m for m in modules() if not m.endswith(".__main__"))  # those run a command
    done = subprocess.run(
        [sys.executable, "-c", code, *names], capture_output=True, text=True, check=False
    )
    assert done.returncode == 0, done.stderr


LAYERS = {
    "bullet_cbf.scenario": ("bullet_cbf.sim", "bullet_cbf.batch", "bullet_cbf.envs"),
    "bullet_cbf.world": ("bullet_cbf.scenario", "bullet_cbf.sim"),
    "bullet_cbf.perception": ("bullet_cbf.scenario", "bullet_cbf.sim"),
    "bullet_cbf.sim": (
        "bullet_cbf.batch",
        "bullet_cbf.experiments",
        "bullet_cbf.figures",
        "bullet_cbf.bench",
        "bullet_cbf.envs",
    ),
    "bullet_cbf.controllers": (
        "bullet_cbf.scenario",
        "bullet_cbf.sim",
        "bullet_cbf.batch",
        "bullet_cbf.experiments",
        "bullet_cbf.figures",
        "bullet_cbf.bench",
        "bullet_cbf.envs",
        "bullet_cbf.falsify",
        "bullet_cbf.cli",
    ),
}
"""Package → what it must not import (docs/layout.md): the schema knows nothing
of the runtime, the world and perception nothing of scenarios, the simulation nothing of
what is built on it, the built-in controllers nothing but the protocol and the formulas."""


def test_the_layers_import_one_way() -> None:
    wrong = [
        f"{m} imports {t}"
        for m, targets in graph().items()
        for package, banned in LAYERS.items()
        if m == package or m.startswith(package + ".")
        for t in targets
        if t.startswith(banned)
    ]
    assert wrong == []


USES_BUILTINS = {"bullet_cbf.envs.safety", "bullet_cbf.bench.qp"}
"""The only modules outside :mod:`bullet_cbf.controllers` that import a built-in: the
safety filter solves the ``cbf_qp`` driver's QP, the QP benchmark times both drivers'.
The rest reaches a controller through its spec (:func:`bullet_cbf.control.resolve`),
when a run, a batch or a video names it: reading or plotting results never imports one."""


def test_the_built_in_controllers_are_imported_only_where_they_are_used() -> None:
    users = {
        m
        for m, targets in graph().items()
        if not m.startswith("bullet_cbf.controllers")
        and any(t == "bullet_cbf.controllers" or t.startswith("bullet_cbf.controllers.")
                for t in targets)
    }  # fmt: skip
    assert users == USES_BUILTINS


def test_batch_folders_from_before_the_layout_still_name_their_controller() -> None:
    """``reproduce alpha-table`` folders store ``bullet_cbf.alpha_table:PaceCar``."""
    from bullet_cbf import control
    from bullet_cbf.experiments.alpha_table.trial import PaceCar

    assert control.resolve("bullet_cbf.alpha_table:PaceCar") is PaceCar


def test_no_module_is_over_400_lines():
    """A module that grows past 400 lines holds more than one idea: split it."""
    package = Path(__file__).resolve().parents[1] / "bullet_cbf"
    long = {
        str(p.relative_to(package)): n
        for p in package.rglob("*.py")
        if (n := len(p.read_text(encoding="utf-8").splitlines())) > 400
    }
    assert not long, long
