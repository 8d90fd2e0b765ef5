"""py.typed promises annotations: every public function and method (the names in a module's
``__all__``, and the public methods of its public classes) annotates every argument and its
return. mypy (in CI) checks that the annotations agree with the code; this checks that they exist."""

from __future__ import annotations

import ast
from pathlib import Path

import vecsketch

SRC = Path(vecsketch.__file__).resolve().parent


def _unannotated(path: Path) -> list[str]:
    tree = ast.parse(path.read_text())
    public: set[str] = set()
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(getattr(t, "id", None) == "__all__" for t in node.targets):
            try:
                public = set(ast.literal_eval(node.value))
            except ValueError:  # a computed __all__: every name the module defines without "_"
                public = {n.name for n in tree.body if isinstance(n, (ast.FunctionDef, ast.ClassDef))
                          and not n.name.startswith("_")}  # fmt: skip

    def check(fn: ast.FunctionDef, name: str) -> list[str]:
        a = fn.args
        args = [*a.posonlyargs, *a.args, *a.kwonlyargs, *(x for x in (a.vararg, a.kwarg) if x)]
        bare = [x.arg for x in args if x.annotation is None and x.arg not in ("self", "cls")]
        no_return = fn.returns is None and fn.name != "__init__"
        return [f"{path.relative_to(SRC)}:{fn.lineno} {name} {bare}{' (no return)' if no_return else ''}"
                ] if bare or no_return else []  # fmt: skip

    out: list[str] = []
    for node in tree.body:
        if isinstance(node, ast.FunctionDef) and node.name in public:
            out += check(node, node.name)
        if isinstance(node, ast.ClassDef) and node.name in public:
            for m in node.body:
                if isinstance(m, ast.FunctionDef) and (not m.name.startswith("_") or m.name == "__init__"):
                    out += check(m, f"{node.name}.{m.name}")
    return out


def test_every_public_function_is_annotated():
    missing = [m for p in sorted(SRC.rglob("*.py")) for m in _unannotated(p)]
    assert not missing, "public functions without annotations:\n" + "\n".join(missing)


def test_the_check_sees_a_missing_annotation(tmp_path, monkeypatch):
    bad = tmp_path / "mod.py"
    bad.write_text('__all__ = ["f", "C"]\n\ndef f(x: int, y):\n    return x\n\n'
                   'class C:\n    def g(self, z: int) -> int:\n        return z\n\n    def h(self):\n        pass\n')
    monkeypatch.setattr(__import__(__name__), "SRC", tmp_path)
    found = _unannotated(bad)
    assert len(found) == 2 and "f ['y'] (no return)" in found[0] and "C.h [] (no return)" in found[1]
