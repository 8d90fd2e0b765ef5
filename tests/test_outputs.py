"""Never lose a user's files: the output manifest (what a run wrote, with checksums), ``--force``
that removes only our own unchanged files, no writing through links, no run overwriting its own
inputs, and one run per ``--out`` folder (the lock)."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from PIL import Image

from vecsketch import export
from vecsketch.atomic import on_written, write_text_atomic
from vecsketch.checkpoint import save_checkpoint
from vecsketch.cli import main
from vecsketch.data import synthetic_clip
from vecsketch.export.demo import demo_sketch
from vecsketch.outputs import (
    LOCK_NAME,
    MANIFEST_NAME,
    FileRecord,
    FolderInUse,
    FolderLock,
    Manifest,
    input_clashes,
    is_output_name,
    recording,
    survey,
)

SRC = str(Path(__file__).resolve().parents[1] / "src")


@pytest.fixture(autouse=True)
def _isolated(tmp_path, monkeypatch):
    """No CLIP weights from the environment; a private flow cache."""
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.delenv("VECSKETCH_CLIP_WEIGHTS", raising=False)
    monkeypatch.delenv("VECSKETCH_DEBUG", raising=False)
    monkeypatch.setenv("VECSKETCH_CACHE", str(tmp_path / "cache"))


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _snapshot(folder: Path) -> dict[str, object]:
    """Every entry under ``folder`` (links not followed): a file's bytes, a link's target, a
    folder's mark; two equal snapshots mean nothing there changed."""
    snap: dict[str, object] = {}
    for here, dirs, files in os.walk(folder):
        for name in dirs + files:
            p = Path(here) / name
            rel = p.relative_to(folder).as_posix()
            if p.is_symlink():
                snap[rel] = ("link", os.readlink(p))
            elif p.is_dir():
                snap[rel] = "dir"
            else:
                snap[rel] = p.read_bytes()
    return snap


def _files(folder: Path) -> set[str]:
    return {p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file()}


def _error(capsys, command: str) -> str:
    err = [line for line in capsys.readouterr().err.strip().splitlines() if line]
    assert len(err) == 1, err
    assert err[0].startswith(f"vecsketch {command}: error: "), err[0]
    return err[0]


@pytest.fixture(scope="module")
def sketches(tmp_path_factory) -> tuple[Path, Path]:
    """Two saved sketches (3 and 2 frames of 32 px) for ``apply``, which exports without
    training: the fastest whole run of the CLI."""
    root = tmp_path_factory.mktemp("sketches")
    three = demo_sketch(synthetic_clip(frames=3, size=32)).save(root / "three" / "sketch.npz")
    two = demo_sketch(synthetic_clip(frames=2, size=32)).save(root / "two" / "sketch.npz")
    return three, two


def _apply(sketch: Path, out: Path, *extra: str) -> int:
    return main(["apply", str(sketch), "--out", str(out), *extra])


# -- the manifest -------------------------------------------------------------------------------


def test_manifest_round_trip_and_status(tmp_path):
    root = tmp_path / "o"
    (root / "svg").mkdir(parents=True)
    (root / "sketch.svg").write_text("<svg/>")
    (root / "svg" / "frame_00000.svg").write_bytes(b"\x00\x01" * 100)
    m = Manifest(root)
    rec = m.record("sketch.svg")
    assert rec == FileRecord("sketch.svg", 6, hashlib.sha256(b"<svg/>").hexdigest())
    m.record(root / "svg" / "frame_00000.svg")  # absolute paths inside root work too
    assert m.save() == root / MANIFEST_NAME
    back = Manifest.load(root)
    assert list(back) == list(m) and len(back) == 2 and "svg/frame_00000.svg" in back
    assert back.status("sketch.svg") == "ours"
    (root / "sketch.svg").write_text("<svG/>")  # same size, other bytes: the checksum tells
    assert back.status("sketch.svg") == "changed"
    (root / "svg" / "frame_00000.svg").unlink()
    assert back.status("svg/frame_00000.svg") == "missing"
    (root / "index.html").write_text("mine")
    assert back.status("index.html") == "unlisted"
    assert Manifest.load(tmp_path / "none") is None
    with pytest.raises(ValueError, match="inside"):
        m.record("../outside.txt")


@pytest.mark.parametrize("text, match", [
    ("{not json", "damaged"),
    ('{"format": "other", "files": []}', "not a vecsketch output manifest"),
    ('{"format": "vecsketch.outputs/1", "files": [{"path": "../../etc/passwd", "size": 1, '
     '"sha256": "' + "0" * 64 + '"}]}', "not a path inside the folder"),
    ('{"format": "vecsketch.outputs/1", "files": [{"path": "a.svg", "size": -1, '
     '"sha256": "' + "0" * 64 + '"}]}', "bad size or sha256"),
])  # fmt: skip
def test_a_damaged_manifest_is_refused(tmp_path, text, match):
    (tmp_path / MANIFEST_NAME).write_text(text)
    with pytest.raises(ValueError, match=match):
        Manifest.load(tmp_path)


def test_every_atomic_write_is_recorded_before_it_is_in_place(tmp_path):
    root = tmp_path / "o"
    seen = []

    def check(path, content):  # an outer hook: the manifest already lists the new content
        seen.append(Path(path).name)

    clip = synthetic_clip(frames=2, size=16)
    with on_written(check), recording(root) as manifest:
        write_text_atomic(root / "sketch.svg", "<svg/>")
        save_checkpoint(root / "checkpoints" / "sketch.pt", {"x": torch.arange(3)})
        demo_sketch(clip).save(root / "sketch.npz")
        export.write_png_frames(clip.frames, root / "png")
        write_text_atomic(tmp_path / "elsewhere.txt", "not in root")
    names = {"sketch.svg", "checkpoints/sketch.pt", "sketch.npz", "png/frame_00000.png",
             "png/frame_00001.png"}  # fmt: skip
    on_disk = json.loads((root / MANIFEST_NAME).read_text())["files"]
    # Every file the writers made, with the checksum of its bytes as they are now.
    assert {f["path"]: f["sha256"] for f in on_disk} == {n: _sha(root / n) for n in names}
    assert {r.path for r in manifest} == names
    assert "elsewhere.txt" in seen and MANIFEST_NAME in seen  # outer hooks see every write

    # The record comes before the rename: a hook that fails leaves the old file in place.
    def fail(path, content):
        raise OSError("no space left")

    with on_written(fail), pytest.raises(OSError):
        write_text_atomic(root / "sketch.svg", "<svg>new</svg>")
    assert (root / "sketch.svg").read_text() == "<svg/>"


def test_a_run_killed_between_record_and_rename_still_owns_the_file(tmp_path):
    root = tmp_path / "o"
    with recording(root) as manifest:
        write_text_atomic(root / "sketch.svg", "version 1")
    # The next version recorded and saved, then the run killed before the rename: the file on
    # disk is the version it replaced, which the record remembers.
    (tmp_path / "next.svg").write_text("version 2")
    manifest.record("sketch.svg", tmp_path / "next.svg")
    manifest.save()
    back = Manifest.load(root)
    assert back.status("sketch.svg") == "ours"
    (root / "sketch.svg").write_text("version 2")  # (the rename had happened)
    assert back.status("sketch.svg") == "ours"
    (root / "sketch.svg").write_text("version 3")  # neither: someone else's
    assert back.status("sketch.svg") == "changed"


def test_names_and_input_clashes(tmp_path):
    assert is_output_name("index.html") and is_output_name("png/frame_00012.png")
    assert is_output_name("checkpoints/chunk_003/atlas_training/atlas_train.pt")
    assert not is_output_name("notes.txt") and not is_output_name("png/mine.png")
    out = tmp_path / "o"
    (out / "png").mkdir(parents=True)
    (out / "input.mp4").write_bytes(b"clip")
    (out / "png" / "frame_00000.png").write_bytes(b"frame")
    (tmp_path / "masks").mkdir()
    (tmp_path / "masks" / "m.png").write_bytes(b"m")
    (out / "own.png").write_bytes(b"x")
    got = input_clashes(out, {"clip": out / "input.mp4", "frames": out / "png",
                              "masks": tmp_path / "masks", "bg": out / "own.png",
                              "here": out, "none": None})  # fmt: skip
    assert got == [("clip", "input.mp4"), ("frames", "png/"), ("here", "./")]


# -- the CLI: inputs, links, files that are not ours ---------------------------------------------


def _tiny_frames(folder: Path) -> None:
    export.write_png_frames(synthetic_clip(frames=3, size=24).frames, folder)


@pytest.mark.parametrize("force", [False, True])
@pytest.mark.parametrize("where", ["clip file", "frame folder", "masks", "atlas", "background"])
def test_an_input_inside_out_is_refused_before_anything_changes(tmp_path, capsys, where, force):
    out = tmp_path / "o"
    frames = tmp_path / "frames"
    _tiny_frames(frames)
    args = ["sketch", str(frames), "--out", str(out), "--quiet", "--steps", "2",
            "--atlas-steps", "5", "--strokes", "3"]  # fmt: skip
    if where == "clip file":
        export.write_mp4(synthetic_clip(frames=3, size=24).frames, out / "input.mp4", fps=10)
        args[1] = str(out / "input.mp4")
    elif where == "frame folder":
        _tiny_frames(out / "png")
        args[1] = str(out / "png")
    elif where == "masks":
        _tiny_frames(out / "on_background")
        args += ["--masks", str(out / "on_background")]
    elif where == "atlas":
        out.mkdir()
        (out / "atlas.pt").write_bytes(b"an atlas")
        args += ["--atlas", str(out / "atlas.pt")]
    else:
        out.mkdir()
        Image.new("RGB", (8, 8), "red").save(out / "preview.png")
        args += ["--background", str(out / "preview.png")]
    before = _snapshot(out)
    assert main(args + (["--force"] if force else [])) == 2
    line = _error(capsys, "sketch")
    assert "never overwrites or removes its own inputs: choose another --out" in line
    assert "earlier run" not in line
    assert _snapshot(out) == before


@pytest.mark.parametrize("force", [False, True])
def test_a_symlinked_output_folder_is_refused_and_its_target_untouched(tmp_path, sketches, capsys,
                                                                       force):  # fmt: skip
    out, mine = tmp_path / "o", tmp_path / "mypngs"
    _tiny_frames(mine)
    (mine / "holiday.png").write_bytes(b"precious")
    out.mkdir()
    (out / "png").symlink_to(mine, target_is_directory=True)
    before, before_out = _snapshot(mine), _snapshot(out)
    assert _apply(sketches[0], out, *(["--force"] if force else [])) == 2
    line = _error(capsys, "apply")
    assert f"png is a symbolic link (to {mine})" in line and "choose another --out" in line
    assert _snapshot(mine) == before and _snapshot(out) == before_out


def test_a_symlinked_output_file_is_refused_and_its_target_untouched(tmp_path, sketches, capsys):
    out = tmp_path / "o"
    assert _apply(sketches[0], out) == 0
    page = tmp_path / "my_page.html"
    page.write_text("my page")
    (out / "index.html").unlink()
    (out / "index.html").symlink_to(page)
    before = _snapshot(out)
    capsys.readouterr()
    assert _apply(sketches[0], out, "--force") == 2
    assert "index.html is a symbolic link" in _error(capsys, "apply")
    assert page.read_text() == "my page" and _snapshot(out) == before


def test_a_users_own_file_with_an_output_name_is_kept_and_named(tmp_path, sketches, capsys):
    out = tmp_path / "o"
    out.mkdir()
    (out / "index.html").write_text("<p>my own page</p>")
    before = _snapshot(out)
    assert _apply(sketches[0], out) == 2  # no run there: not "an earlier run"
    line = _error(capsys, "apply")
    assert "index.html" in line and "not its own" in line and "earlier run" not in line
    assert _apply(sketches[0], out, "--force") == 2
    line = _error(capsys, "apply")
    assert "index.html" in line and "not with --force either" in line
    assert _snapshot(out) == before

    # In a folder of an earlier run too: the manifest does not list it.
    out2 = tmp_path / "o2"
    assert _apply(sketches[0], out2) == 0
    (out2 / "index.html").unlink()
    (out2 / "index.html").write_text("<p>mine</p>")
    capsys.readouterr()
    assert _apply(sketches[0], out2, "--force") == 2
    assert "index.html" in _error(capsys, "apply")
    assert (out2 / "index.html").read_text() == "<p>mine</p>"


def test_an_output_changed_since_is_kept(tmp_path, sketches, capsys):
    out = tmp_path / "o"
    assert _apply(sketches[0], out) == 0
    svg = out / "sketch.svg"
    svg.write_text(svg.read_text().replace("<svg", "<svg data-edited='yes'", 1))
    before = _snapshot(out)
    capsys.readouterr()
    assert _apply(sketches[1], out, "--force") == 2
    line = _error(capsys, "apply")
    assert "sketch.svg (changed since vecsketch wrote it)" in line
    assert _snapshot(out) == before


def test_force_removes_exactly_our_unchanged_outputs(tmp_path, sketches, capsys):
    out, fresh = tmp_path / "o", tmp_path / "fresh"
    assert _apply(sketches[0], out) == 0
    assert (out / "png" / "frame_00002.png").is_file()
    (out / "notes.txt").write_text("mine")
    (out / "png" / "mine.png").write_bytes(b"mine")
    assert _apply(sketches[1], out, "--force") == 0  # 2 frames now: frame_00002 must go
    assert _apply(sketches[1], fresh) == 0
    assert _files(out) == _files(fresh) | {"notes.txt", "png/mine.png"}
    assert (out / "notes.txt").read_text() == "mine"
    # The manifest lists exactly the files the run wrote, with their sizes and checksums.
    listed = {r.path: r for r in Manifest.load(out)}
    assert set(listed) == _files(fresh) - {MANIFEST_NAME}
    for rel, rec in listed.items():
        assert (rec.size, rec.sha256) == ((out / rel).stat().st_size, _sha(out / rel))


def test_a_folder_from_before_manifests_keeps_the_name_rule(tmp_path, sketches, capsys):
    out, fresh = tmp_path / "o", tmp_path / "fresh"
    assert _apply(sketches[0], out) == 0
    (out / MANIFEST_NAME).unlink()  # as a run before manifests left it
    (out / "notes.txt").write_text("mine")
    s = survey(out)
    assert s.legacy and s.earlier_run and not s.foreign
    capsys.readouterr()
    assert _apply(sketches[1], out) == 2
    assert "holds an earlier run; use --force to replace it" in _error(capsys, "apply")
    assert _apply(sketches[1], out, "--force") == 0
    assert _apply(sketches[1], fresh) == 0
    assert _files(out) == _files(fresh) | {"notes.txt"}

    # ... with the link guard too
    legacy = tmp_path / "legacy"
    assert _apply(sketches[0], legacy) == 0
    (legacy / MANIFEST_NAME).unlink()
    elsewhere = tmp_path / "elsewhere"
    (legacy / "svg").rename(elsewhere)
    (legacy / "svg").symlink_to(elsewhere, target_is_directory=True)
    before = _snapshot(elsewhere)
    capsys.readouterr()
    assert _apply(sketches[0], legacy, "--force") == 2
    assert "svg is a symbolic link" in _error(capsys, "apply")
    assert _snapshot(elsewhere) == before


# -- one run per folder --------------------------------------------------------------------------

_HOLD = """
import sys
from vecsketch.outputs import FolderLock
with FolderLock(sys.argv[1]):
    print("held", flush=True)
    sys.stdin.read()
"""


def _holder(folder: Path) -> subprocess.Popen:
    """A process that holds ``folder``'s lock until its stdin closes (or it is killed)."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([SRC, os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.Popen([sys.executable, "-c", _HOLD, str(folder)], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True, env=env)  # fmt: skip
    assert proc.stdout.readline().strip() == "held"
    return proc


@pytest.mark.parametrize("argv", [
    ["apply", "SKETCH", "--force"],
    ["sketch", "FRAMES", "--resume"],
    ["sketch", "FRAMES", "--force"],
    ["demo", "--quick", "--force"],
])  # fmt: skip
def test_a_second_run_on_a_locked_folder_stops_and_touches_nothing(tmp_path, sketches, capsys,
                                                                   argv):  # fmt: skip
    out = tmp_path / "o"
    assert _apply(sketches[0], out) == 0
    frames = tmp_path / "frames"
    _tiny_frames(frames)
    proc = _holder(out)
    try:
        before = _snapshot(out)
        capsys.readouterr()
        args = [{"SKETCH": str(sketches[1]), "FRAMES": str(frames)}.get(a, a) for a in argv]
        assert main([*args[:2], "--out", str(out), *args[2:]]) == 2
        line = _error(capsys, argv[0])
        assert f"is in use by another vecsketch run (pid {proc.pid}, started " in line
        assert _snapshot(out) == before
    finally:
        proc.stdin.close()
        proc.wait(timeout=60)
    assert not (out / LOCK_NAME).exists()  # released by its holder on exit


def test_the_lock_of_a_killed_run_is_taken_over(tmp_path, sketches, capsys):
    out = tmp_path / "o"
    out.mkdir()
    proc = _holder(out)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=60)
    assert json.loads((out / LOCK_NAME).read_text())["pid"] == proc.pid  # left behind
    capsys.readouterr()
    assert _apply(sketches[0], out) == 0
    err = capsys.readouterr().err
    assert f"taking over --out {out} from the run that left its lock (pid {proc.pid}" in err
    assert "which no longer runs" in err
    assert not (out / LOCK_NAME).exists() and (out / "sketch.npz").is_file()


def test_folder_lock_in_the_library(tmp_path):
    proc = _holder(tmp_path)
    try:
        with pytest.raises(FolderInUse, match=f"pid {proc.pid}") as caught:
            FolderLock(tmp_path).acquire()
        assert caught.value.holder["pid"] == proc.pid
    finally:
        proc.stdin.close()
        proc.wait(timeout=60)
    with FolderLock(tmp_path) as lock:
        assert lock.held and lock.taken_over is None
        assert json.loads(lock.path.read_text())["pid"] == os.getpid()
    assert not lock.held and not lock.path.exists()


def _rank_prepares(rank: int, port: int, out: str, holder_pid: int | None, results) -> None:
    import torch.distributed as dist

    from vecsketch import cli

    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank,
                            world_size=2)  # fmt: skip
    try:

        @cli._one_run_per_folder
        def command(args) -> str:
            cli._prepare_out(out, force=True)
            dist.barrier()  # both ranks are past the lock before either reads it
            lock = Path(out) / LOCK_NAME
            pid = json.loads(lock.read_text())["pid"] if lock.exists() else None
            dist.barrier()  # ... and both have read it
            return pid

        try:
            results.put((rank, "ok", command(None), os.getpid()))
        except cli.CliError as exc:
            results.put((rank, "refused", str(exc), os.getpid()))
    finally:
        dist.destroy_process_group()


@pytest.mark.slow  # two gloo processes, about 45 s each
@pytest.mark.parametrize("busy", [False, True])
def test_under_torchrun_rank_0_alone_takes_the_lock_and_every_rank_learns_the_answer(tmp_path,
                                                                                     busy):  # fmt: skip
    import multiprocessing as mp
    import socket

    from spawned import run_spawned

    out = tmp_path / "o"
    out.mkdir()
    proc = _holder(out) if busy else None
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ctx = mp.get_context("spawn")
    results = ctx.Queue()
    try:
        run_spawned(_rank_prepares, [(r, port, str(out), None, results) for r in range(2)],
                    timeout=120, context=ctx)  # fmt: skip
    finally:
        if proc is not None:
            proc.stdin.close()
            proc.wait(timeout=60)
    got = dict((r, (kind, value, pid)) for r, kind, value, pid in (results.get() for _ in range(2)))
    if busy:  # both ranks stop with the holder's pid, neither hangs
        for r in range(2):
            assert got[r][0] == "refused" and f"pid {proc.pid}, started" in got[r][1], got[r]
    else:  # rank 0's pid is in the lock file, which both ranks saw
        assert got[0] == ("ok", got[0][2], got[0][2]) and got[1][:2] == ("ok", got[0][2])
    assert not (out / LOCK_NAME).exists()


def test_a_symlinked_lock_file_is_refused_and_its_target_untouched(tmp_path, sketches, capsys):
    out, target = tmp_path / "o", tmp_path / "precious.txt"
    out.mkdir()
    target.write_text("precious")
    (out / LOCK_NAME).symlink_to(target)
    assert _apply(sketches[0], out) == 2
    assert f"{LOCK_NAME} is a symbolic link" in _error(capsys, "apply")
    assert target.read_text() == "precious" and (out / LOCK_NAME).is_symlink()
    assert sorted(p.name for p in out.iterdir()) == [LOCK_NAME]
