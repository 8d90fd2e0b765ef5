import os

# Must happen before torch is imported: with two threads and OpenMP's default (active) wait
# policy small ops were measured 10-20x slower on these 2-vCPU machines.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import pytest  # noqa: E402
import torch  # noqa: E402
from hypothesis import HealthCheck, settings  # noqa: E402

settings.register_profile(
    "ci",
    max_examples=40,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    derandomize=True,
)
settings.register_profile(
    "thorough",
    max_examples=1000,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
    yield


@pytest.fixture
def isolated_user(tmp_path, monkeypatch):
    """A fresh HOME (no ~/.cache/clip weights), no CLIP weights or debug flag from the
    environment, and a private flow cache: a CLI run as a new user would see it."""
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.delenv("VECSKETCH_CLIP_WEIGHTS", raising=False)
    monkeypatch.delenv("VECSKETCH_DEBUG", raising=False)
    monkeypatch.setenv("VECSKETCH_CACHE", str(tmp_path / "cache"))


def pytest_report_header(config):
    return f"torch {torch.__version__}, threads {torch.get_num_threads()}, " + (
        f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY')}"
    )


def _numba_available() -> bool:
    try:
        import numba  # noqa: F401
    except ImportError:
        return False
    return True


RASTER_BACKENDS = [
    "torch",
    pytest.param(
        "numba",
        marks=pytest.mark.skipif(not _numba_available(), reason="numba is not installed"),
    ),
]


@pytest.fixture(scope="module", params=RASTER_BACKENDS)
def raster_backend(request):
    """Runs a module's tests once per rasterizer backend (module scope: hypothesis refuses
    function-scoped fixtures)."""
    import vecsketch.raster as vr

    previous = vr.set_backend(request.param)
    yield request.param
    vr.set_backend(previous)
