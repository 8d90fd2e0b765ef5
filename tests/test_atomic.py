"""The one atomic writer: all or nothing under the final name, leftovers of killed runs cleaned."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from vecsketch.atomic import (
    TEMP_MARKER,
    atomic_target,
    clean_stale_temporaries,
    write_bytes_atomic,
    write_text_atomic,
)


def test_write_replaces_and_leaves_no_temporary(tmp_path):
    target = tmp_path / "sub" / "a.txt"
    write_text_atomic(target, "old")
    write_text_atomic(target, "new ü")
    assert target.read_text(encoding="utf-8") == "new ü"
    assert sorted(p.name for p in target.parent.iterdir()) == ["a.txt"]


def test_failure_keeps_the_old_file_and_removes_the_temporary(tmp_path):
    target = tmp_path / "frame.png"
    write_bytes_atomic(target, b"good")
    with pytest.raises(RuntimeError, match="disk full"):
        with atomic_target(target) as tmp:
            assert tmp.parent == target.parent and tmp.suffix == ".png"
            tmp.write_bytes(b"hal")
            raise RuntimeError("disk full")
    assert target.read_bytes() == b"good"
    assert [p.name for p in tmp_path.iterdir()] == ["frame.png"]


def test_a_writer_that_writes_nothing_is_an_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="nothing was written"):
        with atomic_target(tmp_path / "x.bin"):
            pass
    assert not (tmp_path / "x.bin").exists()


@pytest.mark.parametrize("name", ["video.mp4", "data", "archive.tar.gz", ".hidden"])
def test_killed_writer_leftover_is_cleaned_but_live_ones_are_kept(tmp_path, name):
    # A process that is killed (SIGKILL) in the middle of a write leaves its temporary behind,
    # whatever the target's suffix (none: the name ends in the writer's pid).
    code = (
        "import os, sys\n"
        "from vecsketch.atomic import atomic_target\n"
        "with atomic_target(sys.argv[1]) as tmp:\n"
        "    tmp.write_bytes(b'partial')\n"
        "    os.kill(os.getpid(), 9)\n"
    )
    target = tmp_path / "out" / name
    proc = subprocess.run([sys.executable, "-c", code, str(target)], capture_output=True)
    assert proc.returncode != 0
    left = [p for p in target.parent.iterdir() if TEMP_MARKER in p.name]
    assert len(left) == 1 and not target.exists()
    live = target.parent / f".other{TEMP_MARKER}{os.getpid()}.png"  # this process is alive
    live.write_bytes(b"in progress")
    (target.parent / f".bare{TEMP_MARKER}{os.getpid()}").write_bytes(b"in progress")  # alive
    removed = clean_stale_temporaries(tmp_path)
    assert removed == left
    assert live.exists() and not left[0].exists()
    assert (target.parent / f".bare{TEMP_MARKER}{os.getpid()}").exists()
    assert clean_stale_temporaries(tmp_path / "missing") == []
