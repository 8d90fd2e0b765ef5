"""Every concept has one home: one definition in the source, and its old import paths hand out
that same object (plain re-exports, or a DeprecationWarning that names the new home).

The truth is the source itself (ast: where each name is defined) and object identity (``is``):
a copy that drifts from its original, or an old path that quietly grows its own version, fails.
"""

from __future__ import annotations

import ast
import importlib
import warnings
from pathlib import Path

import pytest

import vecsketch

ROOT = Path(vecsketch.__file__).resolve().parent

#: name -> the one module (relative to src/vecsketch) that defines it.
HOMES = {
    "Motion": "motion.py",
    "motion_from_affine": "motion.py",
    "motion_from_flow": "motion.py",
    "motion_from_callable": "motion.py",
    "affine_point_map": "motion.py",
    "as_motion": "motion.py",
    "default_motion": "motion.py",
    "warp": "motion.py",
    "nearest_pixel": "imaging.py",
    "contour_map": "contours.py",
    "silhouette": "contours.py",
    "distance_to_region": "contours.py",
    "region_from_alpha": "contours.py",
    "object_region": "contours.py",
    "demo_sketch": "data/demo.py",
    "normalize": "clip/preprocess.py",
    "clip_normalize": None,  # only an alias of vecsketch.clip.normalize: defined nowhere
    "_cv2": None,  # the lazy OpenCV import is vecsketch._opencv.require_cv2
    "require_cv2": "_opencv.py",
    "moved_names": "_deprecated.py",
    "_check_points": "losses/base.py",
    "_check_reduction": "losses/base.py",
    "_check_image_inputs": "losses/base.py",
    "ConsistencyLoss": "losses/consistency.py",
    "WarmupLoss": "losses/consistency.py",
    "map_points": "losses/consistency.py",
}


def _definitions() -> dict[str, list[str]]:
    found: dict[str, list[str]] = {}
    for path in sorted(ROOT.rglob("*.py")):
        rel = path.relative_to(ROOT).as_posix()
        # Module level only: a method (Motion.map_points) is not a second home of a function.
        for node in ast.parse(path.read_text(encoding="utf-8")).body:
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                found.setdefault(node.name, []).append(rel)
    return found


def test_each_concept_is_defined_once_in_its_home():
    defs = _definitions()
    wrong = {name: defs.get(name, []) for name, home in HOMES.items()
             if defs.get(name, []) != ([home] if home else [])}  # fmt: skip
    assert not wrong, f"defined elsewhere or more than once (name: where): {wrong}"


#: (old module, name, new module): plain re-exports, no warning.
REEXPORTS = [
    *[("vecsketch.metrics.motion", n, "vecsketch.motion") for n in
      ("Motion", "motion_from_affine", "motion_from_flow", "motion_from_callable",
       "affine_point_map", "as_motion", "default_motion", "warp")],
    *[("vecsketch.metrics", n, "vecsketch.motion") for n in
      ("Motion", "motion_from_affine", "motion_from_flow", "motion_from_callable",
       "affine_point_map", "as_motion", "default_motion", "warp")],
    ("vecsketch.metrics.report", "default_motion", "vecsketch.motion"),
    ("vecsketch.metrics.region", "nearest_pixel", "vecsketch.imaging"),
    ("vecsketch.losses.structure", "contour_map", "vecsketch.contours"),
    ("vecsketch.losses.structure", "silhouette", "vecsketch.contours"),
    ("vecsketch.losses.region", "distance_to_region", "vecsketch.contours"),
    ("vecsketch.losses.region", "region_from_alpha", "vecsketch.contours"),
    ("vecsketch.losses.region", "object_region", "vecsketch.contours"),
    ("vecsketch.losses", "distance_to_region", "vecsketch.contours"),
    ("vecsketch.losses", "region_from_alpha", "vecsketch.contours"),
    ("vecsketch.export.demo", "demo_sketch", "vecsketch.data"),
    ("vecsketch.data.demo", "demo_sketch", "vecsketch.data"),
    ("vecsketch.losses", "clip_normalize", "vecsketch.clip"),
    ("vecsketch.losses.semantic", "clip_normalize", "vecsketch.clip"),
    ("vecsketch.losses", "ConsistencyLoss", "vecsketch.losses.consistency"),
    ("vecsketch.losses", "WarmupLoss", "vecsketch.losses.consistency"),
    ("vecsketch.losses", "map_points", "vecsketch.losses.consistency"),
]  # fmt: skip


@pytest.mark.parametrize("old, name, new", REEXPORTS, ids=[f"{o}.{n}" for o, n, _ in REEXPORTS])
def test_old_paths_hand_out_the_one_object(old, name, new):
    got = getattr(importlib.import_module(old), name)
    want = getattr(importlib.import_module(new), name if new != "vecsketch.clip" else "normalize")
    assert got is want


#: (old module, name, new "module.name" the warning must name).
DEPRECATED = [
    ("vecsketch.losses.atlas", "ConsistencyLoss", "vecsketch.losses.consistency.ConsistencyLoss"),
    ("vecsketch.losses.atlas", "WarmupLoss", "vecsketch.losses.consistency.WarmupLoss"),
    ("vecsketch.losses.atlas", "map_points", "vecsketch.losses.consistency.map_points"),
    ("vecsketch.losses.atlas", "_check_points", "vecsketch.losses.base._check_points"),
    ("vecsketch.losses.atlas", "_check_reduction", "vecsketch.losses.base._check_reduction"),
    ("vecsketch.losses.filters", "gaussian_blur", "vecsketch.imaging.gaussian_blur"),
    ("vecsketch.losses.filters", "luminance", "vecsketch.imaging.luma"),
]


@pytest.mark.parametrize("old, name, new", DEPRECATED, ids=[f"{o}.{n}" for o, n, _ in DEPRECATED])
def test_deprecated_paths_warn_and_name_the_new_home(old, name, new):
    module = importlib.import_module(old)
    with pytest.warns(DeprecationWarning, match=new.replace(".", r"\.")):
        got = getattr(module, name)
    home, _, attr = new.rpartition(".")
    assert got is getattr(importlib.import_module(home), attr)


def test_from_import_of_a_deprecated_path_works():
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        from vecsketch.losses.atlas import ConsistencyLoss
    from vecsketch.losses.consistency import ConsistencyLoss as new

    assert ConsistencyLoss is new
    assert any(issubclass(w.category, DeprecationWarning) for w in caught)


def test_the_library_itself_never_reads_a_deprecated_path():
    """Only users' old code may go through the warning shims; importing every module of the
    package must not trigger one."""
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        for path in sorted(ROOT.rglob("*.py")):
            parts = list(path.relative_to(ROOT.parent).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            name = ".".join(parts)
            if name in ("vecsketch.__main__", "vecsketch.losses.atlas", "vecsketch.losses.filters"):
                continue
            importlib.import_module(name)
    src = "\n".join(p.read_text(encoding="utf-8") for p in ROOT.rglob("*.py"))
    for old in ("vecsketch.losses.atlas import", "vecsketch.losses.filters import",
                "from vecsketch.losses import filters", "import atlas as"):  # fmt: skip
        assert old not in src, old


def test_missing_opencv_names_what_needed_it(monkeypatch):
    import builtins

    from vecsketch._opencv import require_cv2

    real_import = builtins.__import__

    def fake(name, *args, **kwargs):
        if name == "cv2":
            raise ImportError("no cv2")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", fake)
    with pytest.raises(ImportError, match=r"^contour maps needs OpenCV: pip install opencv-python"):
        require_cv2("contour maps")
