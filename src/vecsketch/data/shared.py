"""Finding the workplace's shared real data (``../shared/data`` next to the project root).

The shared data is not part of the package: installed users won't have it. Tests and benchmarks
reach it only through :func:`shared_data_path`, which fails with a clear message when it is absent.
"""

from __future__ import annotations

import os
from pathlib import Path

ENV_VAR = "VECSKETCH_SHARED_DATA"


def _candidates() -> list[Path]:
    out: list[Path] = []
    if os.environ.get(ENV_VAR):
        out.append(Path(os.environ[ENV_VAR]))
    starts = [Path.cwd(), Path(__file__).resolve()]
    for start in starts:
        for parent in [start, *start.parents]:
            out.append(parent / "shared" / "data")
            out.append(parent.parent / "shared" / "data")
    seen: list[Path] = []
    for p in out:
        if p not in seen:
            seen.append(p)
    return seen


def shared_data_path(name: str | None = None) -> Path:
    """Path of the shared data folder, or of ``name`` inside it (e.g. ``"blackswan"``).

    Looks at ``$VECSKETCH_SHARED_DATA`` first, then for ``shared/data`` beside the project root
    (walking up from the working directory and from this file). Raises ``FileNotFoundError``
    naming every place it looked when nothing is found.
    """
    tried = _candidates()
    for base in tried:
        target = base / name if name else base
        if target.exists():
            return target
    where = "\n  ".join(str((b / name) if name else b) for b in tried[:8])
    raise FileNotFoundError(
        f"shared data {name or ''!s} not found; looked in:\n  {where}\n"
        f"set {ENV_VAR} to the folder that holds it (e.g. ../shared/data)"
    )
