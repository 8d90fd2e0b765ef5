"""The composer keeps its results: small end-to-end runs against outputs stored before the
thin-composer refactor (tests/golden_runs.py says how they were made).

float64 on the CPU must match bit for bit (points, widths, colours and the animated SVG's bytes);
float32 within 1e-6 px. The compiled CPU kernels run in the default suite, the tensor path in the
slow one (the same runs again, another 80 s).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

import golden_runs as golden

pytestmark = pytest.mark.filterwarnings("ignore")


def _params(backend: str, marks=()):
    return [
        pytest.param(case, dtype, backend, id=f"{case}-{dtype}-{backend}", marks=marks)
        for case in golden.CASES
        for dtype in golden.DTYPES
    ]


def _numba_available() -> bool:
    try:
        import numba  # noqa: F401
    except ImportError:
        return False
    return True


@pytest.mark.parametrize(
    "case, dtype, backend",
    _params("numba", [pytest.mark.skipif(not _numba_available(), reason="numba not installed")])
    + _params("torch", [pytest.mark.slow]),
)
def test_same_strokes_as_before_the_refactor(case, dtype, backend):
    import vecsketch.raster as vr

    stored = np.load(golden.golden_path(case, dtype, backend))
    threads = torch.get_num_threads()
    previous = vr.set_backend(backend)
    try:
        torch.set_num_threads(1)  # the stored runs used one thread
        video = golden.CASES[case](dtype)
    finally:
        vr.set_backend(previous)
        torch.set_num_threads(threads)
    now = golden.summary(video)
    for key in ("points", "widths", "colors"):
        assert now[key].dtype == stored[key].dtype, key
        assert now[key].shape == stored[key].shape, key
        if dtype == "float64":
            np.testing.assert_array_equal(now[key], stored[key], err_msg=key)
        else:
            np.testing.assert_allclose(now[key], stored[key], rtol=0, atol=1e-6, err_msg=key)
    if dtype == "float64":
        assert str(now["svg_sha256"]) == str(stored["svg_sha256"])
