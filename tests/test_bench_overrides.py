"""benchmarks/bench_video.py --set KEY=VALUE: SketchConfig overrides of "ours" only."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

from vecsketch import SketchConfig

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_video.py"


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("bench_video_under_test", BENCH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)  # the module only defines things (main() runs under __main__)
    return module


def test_values_parse_as_json_else_strings(bench):
    got = bench.parse_overrides(["contour_target=hed", "trajectory=bernstein", "trajectory_window=12",
                                 "w_semantic=null", "visibility=false", "lr=0.25"])  # fmt: skip
    assert got == dict(contour_target="hed", trajectory="bernstein", trajectory_window=12,
                       w_semantic=None, visibility=False, lr=0.25)  # fmt: skip
    cfg = SketchConfig().replace(**got)  # and they make a valid config
    assert cfg.trajectory_window == 12 and cfg.w_semantic is None and cfg.visibility is False
    assert bench.parse_overrides(None) == {}


@pytest.mark.parametrize("item, words", [("nosuchfield=1", "not a SketchConfig field"),
                                         ("steps", "KEY=VALUE"), ("=3", "KEY=VALUE")])  # fmt: skip
def test_bad_overrides_are_refused_naming_them(bench, item, words):
    with pytest.raises(SystemExit, match=words):
        bench.parse_overrides([item])
