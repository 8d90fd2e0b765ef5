"""Every module of vecsketch imports on its own, and the package has no import cycle.

The cycle checks read the import graph from the source (ast), so they see a cycle whatever order
a test run happens to import things in. An import inside ``if TYPE_CHECKING:`` never runs and is
left out; an import inside a function is a cycle in waiting (it only hides the circle until the
function is first called), so the second check counts those too.
"""

from __future__ import annotations

import ast
import functools
import os
import subprocess
import sys
from pathlib import Path

import pytest

import vecsketch

SRC = Path(vecsketch.__file__).resolve().parent.parent
PACKAGE = "vecsketch"
# Runs the command line when imported.
NOT_IMPORTABLE = {"vecsketch.__main__"}


def _modules() -> dict[str, tuple[Path, bool]]:
    """Dotted name -> (source file, is a package)."""
    out = {}
    for path in sorted((SRC / PACKAGE).rglob("*.py")):
        parts = list(path.relative_to(SRC).with_suffix("").parts)
        is_package = parts[-1] == "__init__"
        if is_package:
            parts.pop()
        out[".".join(parts)] = (path, is_package)
    return out


def _is_type_checking(node: ast.If) -> bool:
    t = node.test
    return (isinstance(t, ast.Name) and t.id == "TYPE_CHECKING") or (
        isinstance(t, ast.Attribute) and t.attr == "TYPE_CHECKING"
    )


def _imports(tree: ast.AST, *, in_function: bool = False):
    """Yield (import node, inside a function?) for every import that can run."""
    for node in ast.iter_child_nodes(tree):
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node, in_function
        elif isinstance(node, ast.If) and _is_type_checking(node):
            for child in node.orelse:
                yield from _imports(
                    ast.Module(body=[child], type_ignores=[]), in_function=in_function
                )
        else:
            inner = in_function or isinstance(
                node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)
            )
            yield from _imports(node, in_function=inner)


@functools.cache
def import_graph() -> dict[str, dict[str, set[str]]]:
    """importer -> {imported vecsketch module: {"top" | "function (line N)", ...}}.

    ``import a.b.c`` and ``from a.b import c`` also run the ``__init__`` of every package on the
    way, except the importer's own packages (those are already being imported when it runs).
    ``from pkg import name`` depends on the submodule ``pkg.name`` when there is one, else on
    ``pkg`` itself (its ``__init__`` must have defined ``name``).
    """
    mods = _modules()
    graph: dict[str, dict[str, set[str]]] = {m: {} for m in mods}
    for mod, (path, is_package) in mods.items():
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        base = mod if is_package else mod.rpartition(".")[0]
        for node, in_function in _imports(tree):
            where = f"function (line {node.lineno})" if in_function else "top"
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            else:
                if node.level:
                    parts = base.split(".")
                    parts = parts[: len(parts) - node.level + 1]
                    pkg = ".".join(parts + ([node.module] if node.module else []))
                else:
                    pkg = node.module or ""
                for a in node.names:
                    sub = f"{pkg}.{a.name}"
                    targets.append(sub if sub in mods else pkg)
            for target in targets:
                if target.split(".")[0] != PACKAGE:
                    continue
                while target not in mods:  # `import vecsketch.x.attr`-like spellings
                    target = target.rpartition(".")[0]
                chain = target.split(".")
                needed = {".".join(chain[:k]) for k in range(1, len(chain))} | {target}
                for dep in needed:
                    if dep != mod and not mod.startswith(dep + "."):
                        graph[mod].setdefault(dep, set()).add(where)
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of ``graph`` as [a, b, ..., a], or None if it is acyclic."""
    state: dict[str, int] = {}  # 1 on the stack, 2 done
    stack: list[str] = []

    def visit(u: str) -> list[str] | None:
        state[u] = 1
        stack.append(u)
        for v in sorted(graph.get(u, ())):
            if state.get(v) == 1:
                return stack[stack.index(v) :] + [v]
            if v not in state:
                found = visit(v)
                if found:
                    return found
        stack.pop()
        state[u] = 2
        return None

    for u in sorted(graph):
        if u not in state:
            found = visit(u)
            if found:
                return found
    return None


def _edges(graph, *, top_only: bool) -> dict[str, set[str]]:
    return {
        a: {b for b, kinds in deps.items() if not top_only or "top" in kinds}
        for a, deps in graph.items()
    }


def test_find_cycle_finds_a_cycle_and_only_a_cycle():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": set()}) is None
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b", "c"}, "b": {"c"}, "c": set()}) is None  # a diamond


def test_import_graph_reads_relative_function_and_type_checking_imports():
    graph = import_graph()
    # vecsketch/clip/vit.py: `from .tower import ...` (relative, top level)
    assert graph["vecsketch.clip.vit"]["vecsketch.clip.tower"] == {"top"}
    # vecsketch/atlas/train.py imports the affine initialisation inside a function
    assert all(
        k.startswith("function") for k in graph["vecsketch.atlas.train"]["vecsketch.atlas.init"]
    )
    # vecsketch/atlas/metrics.py names LayeredAtlas only for the type checker
    assert "vecsketch.atlas.model" not in graph["vecsketch.atlas.metrics"]


def test_no_import_cycle_between_top_level_imports():
    cycle = find_cycle(_edges(import_graph(), top_only=True))
    assert cycle is None, "module-level import cycle: " + " -> ".join(cycle)


def test_no_import_cycle_hidden_in_a_function_level_import():
    cycle = find_cycle(_edges(import_graph(), top_only=False))
    assert cycle is None, "import cycle (counting imports inside functions): " + " -> ".join(cycle)


def test_atlas_model_imports_export_and_metrics_at_the_top():
    """The model used to import them inside its methods, to dodge export importing the model."""
    graph = import_graph()
    deps = graph["vecsketch.atlas.model"]
    for other in ("vecsketch.atlas.export", "vecsketch.atlas.metrics"):
        assert deps.get(other) == {"top"}, (other, deps.get(other))
        assert "vecsketch.atlas.model" not in graph[other]


_IMPORT_EACH = """
import importlib, sys, traceback
failed = []
for name in sys.argv[1:]:
    # A clean vecsketch for each module (torch and the rest stay loaded: they take no part in a
    # vecsketch cycle, and a fresh interpreter per module would cost seconds each).
    for loaded in [m for m in sys.modules if m == "vecsketch" or m.startswith("vecsketch.")]:
        del sys.modules[loaded]
    try:
        importlib.import_module(name)
    except Exception:
        failed.append(name + ":\\n" + traceback.format_exc(limit=-3))
print("\\n".join(failed))
sys.exit(1 if failed else 0)
"""


@pytest.mark.slow  # one interpreter per module: about a minute (the default suite stays under 15 minutes)
def test_every_module_imports_first_in_a_clean_interpreter():
    names = sorted(set(_modules()) - NOT_IMPORTABLE)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(SRC), os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.run(
        [sys.executable, "-c", _IMPORT_EACH, *names],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
