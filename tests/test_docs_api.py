"""The API pages (``docs/api/*.md``) are runnable: every ```python block runs, in a fresh
namespace, in a fresh interpreter per page; and every public function and class of the library
has a runnable example in some ```python block of the docs or in ``examples/``."""

from __future__ import annotations

import importlib
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = sorted(p for p in (ROOT / "docs" / "api").glob("*.md") if p.name != "index.md")
BLOCK = re.compile(r"^```python\n(.*?)^```", re.S | re.M)

#: The public modules: each one's ``__all__`` is its API.
MODULES = (
    "vecsketch", "vecsketch.bezier", "vecsketch.raster", "vecsketch.svg", "vecsketch.color",
    "vecsketch.imaging", "vecsketch.video", "vecsketch.flow", "vecsketch.motion", "vecsketch.atlas",
    "vecsketch.clip", "vecsketch.contours", "vecsketch.losses", "vecsketch.init",
    "vecsketch.visibility", "vecsketch.export", "vecsketch.metrics", "vecsketch.data",
    "vecsketch.distributed", "vecsketch.long_clip", "vecsketch.atomic", "vecsketch.checkpoint",
    "vecsketch.interrupt", "vecsketch.sketch_video", "vecsketch.config", "vecsketch.sketcher",
    "vecsketch.phases", "vecsketch.optimize",
    "vecsketch.outputs",
    "vecsketch.edges",
    "vecsketch.trajectory",
    "vecsketch.notebook",
)  # fmt: skip

_RUNNER = r"""
import sys, traceback
page, blocks = sys.argv[1], eval(open(sys.argv[2]).read())
for line, src in blocks:
    try:
        exec(compile("\n" * (line - 1) + src, page, "exec"), {"__name__": "__main__"})
    except Exception:
        traceback.print_exc()
        print(f"FAILED: the block at {page}:{line}", file=sys.stderr)
        sys.exit(1)
"""


def blocks_of(text: str) -> list[tuple[int, str]]:
    """(first line of the code, code) of every ```python block."""
    return [(text.count("\n", 0, m.start(1)) + 1, m.group(1)) for m in BLOCK.finditer(text)]


@pytest.mark.parametrize("page", PAGES, ids=[p.stem for p in PAGES])
def test_api_page_runs(page, tmp_path):
    blocks = blocks_of(page.read_text())
    assert blocks, f"{page.name} has no python block"
    (tmp_path / "blocks.txt").write_text(repr(blocks))
    (tmp_path / "run.py").write_text(_RUNNER)
    env = {k: v for k, v in os.environ.items()
           if k not in ("VECSKETCH_CLIP_WEIGHTS", "WORLD_SIZE", "RANK")}  # fmt: skip
    env.update(HOME=str(tmp_path / "home"), VECSKETCH_CACHE=str(tmp_path / "cache"),
               OMP_WAIT_POLICY="PASSIVE", VECSKETCH_RASTER_BACKEND="torch",
               PYTHONPATH=os.pathsep.join([str(ROOT / "src"), env.get("PYTHONPATH", "")]))  # fmt: skip
    work = tmp_path / "work"
    work.mkdir()
    run = subprocess.run([sys.executable, str(tmp_path / "run.py"), str(page.relative_to(ROOT)),
                          str(tmp_path / "blocks.txt")], cwd=work, env=env, capture_output=True,
                         text=True, timeout=600)  # fmt: skip
    assert run.returncode == 0, run.stderr[-4000:]


def _public(module: str) -> list[str]:
    mod = importlib.import_module(module)
    return [n for n in mod.__all__ if callable(getattr(mod, n))]


def test_every_public_function_and_class_has_a_runnable_example():
    assert PAGES, "docs/api/ has no page"
    texts = [p.read_text() for p in [*ROOT.glob("docs/**/*.md"), ROOT / "README.md"]]
    code = "\n".join(src for t in texts for _, src in blocks_of(t))
    code += "\n".join(p.read_text() for p in (ROOT / "examples").glob("*.py"))
    missing = {m: [n for n in _public(m) if not re.search(rf"\b{re.escape(n)}\b", code)]
               for m in MODULES}  # fmt: skip
    missing = {m: names for m, names in missing.items() if names}
    assert not missing, f"no example in docs/ python blocks or examples/ for: {missing}"


def test_the_runner_reports_the_failing_block(tmp_path):
    # The harness itself: a page whose second block fails names that block's line.
    page = tmp_path / "p.md"
    page.write_text("x\n```python\na = 1\n```\ntext\n```python\nassert False, 'boom'\n```\n")
    blocks = blocks_of(page.read_text())
    assert blocks == [(3, "a = 1\n"), (7, "assert False, 'boom'\n")]
    (tmp_path / "b.txt").write_text(repr(blocks))
    (tmp_path / "run.py").write_text(_RUNNER)
    run = subprocess.run([sys.executable, str(tmp_path / "run.py"), "p.md", str(tmp_path / "b.txt")],
                         capture_output=True, text=True)  # fmt: skip
    assert run.returncode == 1 and "p.md:7" in run.stderr and 'line 7' in run.stderr
