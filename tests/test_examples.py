"""Every script in ``examples/`` runs as its docstring says (small budgets) and writes its
outputs: the runnable examples the docs point to stay runnable (slow suite; the default suite
checks that every script has its small run listed)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"

# Arguments that keep each run to seconds; "--out" is added for the scripts that take it.
SMALL = {
    "app_fill.py": ["--frames", "6", "--size", "64"],
    "app_overlay.py": ["--frames", "6", "--size", "64"],
    "app_recolor.py": ["--frames", "6", "--size", "64"],
    "app_resize.py": ["--frames", "6", "--size", "48"],
    "fit_strokes.py": ["--steps", "20", "--strokes", "12", "--size", "64"],
    "hard_motion_pieces.py": ["--frames", "8", "--size", "64", "--strokes", "10", "--steps", "12"],
    "init_strokes.py": [],
    "long_clip.py": ["--frames", "20", "--size", "48", "--chunk-frames", "10", "--overlap", "3",
                     "--strokes", "6", "--steps", "8", "--atlas-steps", "30"],  # fmt: skip
    "losses_atlas.py": [],
    "losses_semantic.py": [],
    "metrics_table.py": [],
}


def test_every_example_has_a_small_run():
    assert sorted(p.name for p in EXAMPLES.glob("*.py")) == sorted(SMALL)


@pytest.mark.slow  # about 1.5 minutes for all of them: in CI's slow suite
@pytest.mark.parametrize("name", sorted(SMALL))
def test_example_runs(name, tmp_path):
    script = EXAMPLES / name
    args = list(SMALL[name])
    takes_out = '"--out"' in script.read_text()
    if takes_out:
        args += ["--out", str(tmp_path / "out")]
    env = {k: v for k, v in os.environ.items() if k != "VECSKETCH_CLIP_WEIGHTS"}
    src = str(EXAMPLES.parent / "src")
    env.update(HOME=str(tmp_path / "home"), VECSKETCH_CACHE=str(tmp_path / "cache"),
               OMP_WAIT_POLICY="PASSIVE", VECSKETCH_RASTER_BACKEND="torch",
               PYTHONPATH=os.pathsep.join([src, env.get("PYTHONPATH", "")]))  # fmt: skip
    run = subprocess.run([sys.executable, str(script), *args], cwd=tmp_path, env=env,
                         capture_output=True, text=True, timeout=600)  # fmt: skip
    assert run.returncode == 0, run.stderr[-3000:]
    assert "Traceback" not in run.stderr
    if takes_out:
        written = [p for p in (tmp_path / "out").rglob("*") if p.is_file()]
        assert written and all(p.stat().st_size > 0 for p in written), written
