"""``vecsketch sketch --resume`` checks what the run was made from (issue 19, item 5): another
clip of the same size, or masks added or dropped, is one line naming what differs, and nothing
of the earlier run is touched."""

from __future__ import annotations

from pathlib import Path

import pytest

from vecsketch import export
from vecsketch.cli import main
from vecsketch.data import synthetic_clip

TINY = ["--size", "24", "--strokes", "3", "--steps", "4", "--atlas-steps", "5",
        "--frames-per-step", "2", "--checkpoint-every", "1", "--quiet"]  # fmt: skip


pytestmark = pytest.mark.usefixtures("isolated_user")  # tests/conftest.py


def _frames(root: Path, seed: int) -> tuple[Path, Path]:
    clip = synthetic_clip(frames=4, size=24, seed=seed)
    export.write_png_frames(clip.frames, root / f"frames{seed}")
    export.write_png_frames(clip.masks.float().expand(-1, 3, -1, -1), root / f"masks{seed}")
    return root / f"frames{seed}", root / f"masks{seed}"


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {p.relative_to(folder).as_posix(): p.read_bytes()
            for p in folder.rglob("*") if p.is_file()}  # fmt: skip


def _error(capsys) -> str:
    err = [line for line in capsys.readouterr().err.strip().splitlines()
           if not line.startswith("vecsketch: warning: ")]  # fmt: skip
    assert len(err) == 1, err
    return err[0]


@pytest.mark.filterwarnings("ignore")
def test_resume_refuses_another_clip_and_added_masks(tmp_path, capsys):
    frames_a, masks_a = _frames(tmp_path, 0)
    frames_b, _ = _frames(tmp_path, 1)
    out = tmp_path / "out"
    assert main(["sketch", str(frames_a), "--out", str(out), *TINY]) == 0
    before = _snapshot(out)
    capsys.readouterr()
    # another clip of the same frame count and size
    assert main(["sketch", str(frames_b), "--out", str(out), "--resume", *TINY]) == 2
    line = _error(capsys)
    assert "cannot resume from" in line and "other frames" in line, line
    # the same frames, masks added
    assert main(["sketch", str(frames_a), "--masks", str(masks_a), "--crop", "none", "--out",
                 str(out), "--resume", *TINY]) == 2  # fmt: skip
    line = _error(capsys)
    assert "without masks, this run has masks" in line, line
    assert _snapshot(out) == before  # nothing of the earlier run touched
    # the same clip resumes
    assert main(["sketch", str(frames_a), "--out", str(out), "--resume", *TINY]) == 0
