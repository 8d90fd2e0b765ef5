"""The benchmark scripts' own logic: bench_tradeoff's verdict on issue 16's targets 1 and 4,
and bench_end_to_end against a reference checkout (slow: two tiny end-to-end runs)."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _module(name: str):
    spec = importlib.util.spec_from_file_location(f"{name}_under_test", ROOT / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)  # the scripts only define things (main() runs under __main__)
    return module


@pytest.fixture(scope="module")
def tradeoff():
    return _module("bench_tradeoff")


def _row(**kw):
    base = dict(flicker_dis=0.2, flicker_farneback=0.2, chamfer=1.0, edge_recall=1.0, edge_recall_worst=1.0)
    return base | kw


def test_tradeoff_judges_flicker_against_the_steadier_edges_and_fidelity_against_frame_wise(tradeoff):
    steadier = {"dis": 0.4, "farneback": 0.5}
    fw = _row()
    row = _row(flicker_dis=0.29, flicker_farneback=0.37, chamfer=1.1, edge_recall=0.9, edge_recall_worst=0.8)
    tradeoff.judge(row, fw, steadier)
    assert row["flicker_dis_ratio"] == pytest.approx(0.725) and row["flicker_farneback_ratio"] == pytest.approx(0.74)
    assert row["chamfer_ratio"] == pytest.approx(1.1) and row["recall_ratio"] == pytest.approx(0.9)
    assert row["worst_recall_ratio"] == pytest.approx(0.8)
    assert row["coherent"] and row["faithful"] and row["both"]  # every bound is inclusive


@pytest.mark.parametrize("change, coherent, faithful", [
    (dict(flicker_farneback=0.38), False, True),   # 0.76x under Farneback alone fails target 1
    (dict(flicker_dis=0.31), False, True),         # ... and under DIS alone
    (dict(chamfer=1.11), True, False),             # chamfer 1.11x
    (dict(edge_recall=0.89), True, False),         # recall 0.89x
    (dict(edge_recall_worst=0.79), True, False),   # worst-frame recall 0.79x
])  # fmt: skip
def test_tradeoff_each_bound_can_fail_alone(tradeoff, change, coherent, faithful):
    fw = _row()
    row = _row(flicker_dis=0.29, flicker_farneback=0.37)
    judged = row | change
    tradeoff.judge(judged, fw, {"dis": 0.4, "farneback": 0.5})
    assert (judged["coherent"], judged["faithful"], judged["both"]) == (coherent, faithful, False)


@pytest.mark.slow
def test_end_to_end_against_the_same_tree_gives_the_same_sketch(tmp_path):
    out = tmp_path / "e2e.json"
    proc = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "bench_end_to_end.py"), "--reference", str(ROOT / "src"),
         "--clips", "synthetic", "--quick", "--no-warmup", "--json", str(out)],
        capture_output=True, text=True, timeout=1200,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    rows = json.loads(out.read_text())["rows"]
    assert len(rows) == 1 and rows[0]["same_sketch"] is True
    for side in ("ours", "reference"):
        r = rows[0][side]
        assert r["atlas_s"] > 0 and r["sketch_s"] > 0 and r["total_s"] == pytest.approx(r["atlas_s"] + r["sketch_s"])
        assert r["peak_mb"] > 0 and len(r["sha256"]) == 64
    assert "| synthetic |" in proc.stdout


def test_end_to_end_refuses_a_reference_that_is_not_a_src_folder(tmp_path):
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_end_to_end.py"), "--reference",
                           str(tmp_path)], capture_output=True, text=True, timeout=120)  # fmt: skip
    assert proc.returncode == 2 and "expected a src folder holding vecsketch/" in proc.stderr
