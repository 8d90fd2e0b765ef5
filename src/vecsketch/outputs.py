"""What a run wrote: the one home of the output names, the output manifest and the folder lock.

A command writes everything into one folder (``--out``). Three things keep a user's own files
there safe:

* **The names** a run writes, relative to the folder: :data:`EXPORT_NAMES` (what
  :func:`vecsketch.export.export_all` writes), :data:`OUTPUT_FILES` and :data:`OUTPUT_FOLDERS`
  (everything the commands write, as file names and as folders with the patterns of the names
  in them), :data:`CHECKPOINT_FILES` and :data:`CHUNK_FILES` (checkpoints). Nothing else in the
  folder is ever touched.
* **The manifest**, ``vecsketch-manifest.json`` (:class:`Manifest`): every file the run wrote,
  with its size and SHA-256. :func:`recording` keeps it up to date while the run goes: every file
  vecsketch writes goes through :mod:`vecsketch.atomic`, whose :func:`~vecsketch.atomic.on_written`
  hook records it just before the file is renamed into place, so even a run killed with
  ``kill -9`` leaves a manifest that knows its files. A file is *ours* when the manifest lists it
  and its size and checksum still match; a file at one of our names that the manifest does not
  list (a user's own ``index.html``), or that changed since it was written, is not ours and is
  never removed. :func:`survey` sorts a folder's files so; :func:`input_clashes` finds a run's
  inputs among the files it would write or remove.
* **The lock**, ``.vecsketch.lock`` (:class:`FolderLock`): one run per folder at a time. It is an
  ``fcntl.flock`` lock, which the kernel releases when its process ends however it ends; the file
  holds the holder's pid and start time for the message another run gives.

A folder written before manifests existed has none: there a file is ours by its name alone, as
long as the folder holds a run's result or checkpoints (``sketch.npz``, ``atlas.pt`` or a file in
``checkpoints/``); in a folder with neither, files at our names are the user's.

Nothing here follows a symbolic link: a link at one of our names (a file, or a folder such as
``png -> ~/mypngs``) is reported by :func:`survey` and never written or removed through.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import hashlib
import json
import os
import re
import socket
import stat
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from pathlib import Path, PurePosixPath

from vecsketch._checks import describe
from vecsketch.atomic import _process_alive, on_written, write_text_atomic

__all__ = [
    "MANIFEST_NAME",
    "LOCK_NAME",
    "CHECKPOINTS",
    "EXPORT_NAMES",
    "OUTPUT_FILES",
    "OUTPUT_FOLDERS",
    "CHECKPOINT_FILES",
    "CHUNK_FILES",
    "RESULT_FILE",
    "PLAN_FILE",
    "is_output_name",
    "named_files",
    "chunk_checkpoints",
    "FileRecord",
    "Manifest",
    "recording",
    "Survey",
    "survey",
    "input_clashes",
    "FolderLock",
    "FolderInUse",
    "describe_holder",
]

#: The output manifest, in the output folder.
MANIFEST_NAME = "vecsketch-manifest.json"
#: The lock file of a running command, in the output folder (removed when the run ends).
LOCK_NAME = ".vecsketch.lock"
#: The checkpoint folder in an output folder.
CHECKPOINTS = "checkpoints"
_FORMAT = "vecsketch.outputs/1"

#: What :func:`vecsketch.export.export_all` writes, by its keys: a file, or a folder of frames.
EXPORT_NAMES: dict[str, str] = {
    "npz": "sketch.npz",
    "svg": "sketch.svg",
    "lottie": "sketch.json",
    "svg_frames": "svg",
    "png": "png",
    **{f: f"sketch.{f}" for f in ("mp4", "webm", "gif")},
    **{f"{p}_{f}": f"{p}.{f}" for p in ("input", "overlay") for f in ("mp4", "webm", "gif")},
    "preview": "preview.png",
    "html": "index.html",
}

#: A sketcher's checkpoints in its checkpoint folder; a long clip's chunk folders
#: (``chunk_003/``) hold the same and the finished chunk's ``result.pt`` (:data:`RESULT_FILE`); ``chunks.json`` is the
#: long clip's plan.
CHECKPOINT_FILES = ("sketch.pt", "atlas.pt", "atlas_training/atlas_train.pt")
RESULT_FILE = "result.pt"
CHUNK_FILES = (*CHECKPOINT_FILES, RESULT_FILE)
PLAN_FILE = "chunks.json"

_FOLDERS_OF_FRAMES = ("svg", "png", "on_background")
#: Every file the commands write at the top of the output folder.
OUTPUT_FILES: tuple[str, ...] = (
    *(name for name in EXPORT_NAMES.values() if name not in _FOLDERS_OF_FRAMES),
    "atlas.pt", "on_background.mp4", "on_background.gif",
)  # fmt: skip
#: The folders the commands write, each with the patterns (regular expressions on the path
#: relative to the folder, POSIX) of the names written there.
OUTPUT_FOLDERS: dict[str, tuple[str, ...]] = {
    "svg": (r"frame_\d+\.svg",),
    "png": (r"frame_\d+\.png",),
    "on_background": (r"frame_\d+\.png",),
    "atlas": (r"(reconstruction|comparison|alpha)\.mp4",
              r"atlas_(foreground|background|foreground_used)\.png",
              r"frame_\d+_(reconstruction|alpha)\.png", r"psnr\.json"),
    CHECKPOINTS: (*(re.escape(f) for f in CHECKPOINT_FILES), re.escape(PLAN_FILE),
                  *(rf"chunk_\d+/{re.escape(f)}" for f in CHUNK_FILES)),
}  # fmt: skip

_FILE_RULES = {k: re.compile("|".join(f"(?:{p})" for p in v)) for k, v in OUTPUT_FOLDERS.items()}
# The folders on the way to a pattern's files (checkpoints/chunk_003, .../atlas_training).
_DIR_RULES = {
    k: re.compile("|".join(f"(?:{'/'.join(p.split('/')[: i + 1])})"
                           for p in v for i in range(p.count("/")))) if any("/" in p for p in v)
    else None
    for k, v in OUTPUT_FOLDERS.items()
}  # fmt: skip


def _rel(path: str | os.PathLike) -> str:
    return PurePosixPath(Path(path).as_posix()).as_posix()


def is_output_name(path: str | os.PathLike) -> bool:
    """Whether a file at ``path`` (relative to an output folder) is one a run may write.

    The manifest and every name of :data:`OUTPUT_FILES` and :data:`OUTPUT_FOLDERS` are; the lock
    file is not (it is never a run's output).
    """
    rel = _rel(path)
    if rel in OUTPUT_FILES or rel == MANIFEST_NAME:
        return True
    top, _, rest = rel.partition("/")
    return bool(rest) and top in _FILE_RULES and _FILE_RULES[top].fullmatch(rest) is not None


def _is_output_dir(rel: str) -> bool:
    """Whether a folder at ``rel`` is one a run writes into (``png``, ``checkpoints/chunk_003``)."""
    top, _, rest = rel.partition("/")
    if top not in OUTPUT_FOLDERS:
        return False
    rule = _DIR_RULES[top]
    return not rest or (rule is not None and rule.fullmatch(rest) is not None)


def _walk(folder: Path) -> Iterator[tuple[str, os.DirEntry]]:
    """(path relative to ``folder``, entry) of everything under it, links not followed."""
    stack = [("", folder)]
    while stack:
        prefix, here = stack.pop()
        try:
            entries = sorted(os.scandir(here), key=lambda e: e.name)
        except (FileNotFoundError, NotADirectoryError):
            continue
        for e in entries:
            rel = prefix + e.name
            yield rel, e
            if e.is_dir(follow_symlinks=False):
                stack.append((rel + "/", Path(e.path)))


def _outputs_in(folder: Path) -> Iterator[tuple[str, os.DirEntry]]:
    """(rel, entry) of every file, folder or link at an output name in ``folder``."""
    try:
        top = {e.name: e for e in os.scandir(folder)}
    except FileNotFoundError:
        return
    for name in (*OUTPUT_FILES, MANIFEST_NAME, *OUTPUT_FOLDERS):
        e = top.get(name)
        if e is None:
            continue
        yield name, e
        if name in OUTPUT_FOLDERS and e.is_dir(follow_symlinks=False):
            for rel, sub in _walk(Path(e.path)):
                full = f"{name}/{rel}"
                if sub.is_dir(follow_symlinks=False) or sub.is_symlink():
                    if _is_output_dir(full) or is_output_name(full):
                        yield full, sub
                elif is_output_name(full):
                    yield full, sub


def named_files(folder: str | os.PathLike) -> list[str]:
    """The regular files in ``folder`` at output names (:func:`is_output_name`), relative POSIX
    paths: what a run made before manifests would have written. Links are not followed."""
    folder = Path(folder)
    return [rel for rel, e in _outputs_in(folder) if e.is_file(follow_symlinks=False)]


def _links(folder: Path) -> list[str]:
    return [rel for rel, e in _outputs_in(folder) if e.is_symlink()]


def chunk_checkpoints(checkpoint_dir: str | os.PathLike) -> list[Path]:
    """The checkpoint files of a long clip's chunks in ``checkpoint_dir`` (``chunk_003/sketch.pt``,
    ... :data:`CHUNK_FILES`): regular files only, none reached through a symbolic link."""
    ckdir = Path(checkpoint_dir)
    rule = re.compile(r"chunk_\d+/(?:" + "|".join(re.escape(f) for f in CHUNK_FILES) + ")")
    if not ckdir.is_dir() or ckdir.is_symlink():
        return []
    return [ckdir / rel for rel, e in _walk(ckdir)
            if rule.fullmatch(rel) and e.is_file(follow_symlinks=False)]  # fmt: skip


# ----------------------------------------------------------------------------------- manifest


@dataclasses.dataclass(frozen=True)
class FileRecord:
    """One file a run wrote: ``path`` relative to the output folder (POSIX), ``size`` in bytes
    and the SHA-256 of its content (hex)."""

    path: str
    size: int
    sha256: str

    @classmethod
    def of(cls, path: str, file: str | os.PathLike) -> FileRecord:
        """The record of ``file``'s content under the name ``path``."""
        h = hashlib.sha256()
        size = 0
        with open(file, "rb") as f:
            while block := f.read(1 << 20):
                h.update(block)
                size += len(block)
        return cls(path, size, h.hexdigest())


def _check_rel(rel: object, where: str) -> str:
    """A manifest path: relative, inside the folder (no ``..``), POSIX."""
    if not isinstance(rel, str) or not rel:
        raise ValueError(f"{where}: a path must be a non-empty string, got {describe(rel)}")
    parts = rel.split("/")
    if rel.startswith("/") or "\\" in rel or any(p in ("", ".", "..") for p in parts):
        raise ValueError(f"{where}: {rel!r} is not a path inside the folder")
    return rel


class Manifest:
    """The files a run wrote into ``root``: ``root/vecsketch-manifest.json``.

    A record is made just before the file is renamed into place, so the file on disk is the
    recorded version or, when the run was killed in between, the one it replaced: the record
    remembers that one too (``earlier``) and both count as ours.

    Args:
        root: the output folder.
    """

    def __init__(self, root: str | os.PathLike) -> None:
        self.root = Path(root)
        self._files: dict[str, FileRecord] = {}
        self._earlier: dict[str, FileRecord] = {}

    @property
    def path(self) -> Path:
        """``root/vecsketch-manifest.json``."""
        return self.root / MANIFEST_NAME

    def __len__(self) -> int:
        return len(self._files)

    def __iter__(self) -> Iterator[FileRecord]:
        return iter(list(self._files.values()))

    def __contains__(self, path: object) -> bool:
        return isinstance(path, (str, os.PathLike)) and _rel(path) in self._files

    @classmethod
    def load(cls, root: str | os.PathLike) -> Manifest | None:
        """The manifest in ``root``; None when there is none.

        Raises:
            ValueError: the file is damaged, not a manifest, a symbolic link, or lists a path
                outside ``root``.
        """
        m = cls(root)
        p = m.path
        if p.is_symlink():
            raise ValueError(f"{p} is a symbolic link, not vecsketch's manifest")
        if not p.exists():
            return None
        try:
            doc = json.loads(p.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, ValueError) as exc:
            raise ValueError(f"{p} is damaged ({exc})") from None
        if not isinstance(doc, dict) or doc.get("format") != _FORMAT:
            raise ValueError(f"{p} is not a vecsketch output manifest (format {_FORMAT})")
        files = doc.get("files")
        if not isinstance(files, list):
            raise ValueError(f"{p} is damaged: 'files' must be a list")
        for i, entry in enumerate(files):
            where = f"{p} files[{i}]"
            try:
                rec = FileRecord(_check_rel(entry["path"], where), entry["size"], entry["sha256"])
                earlier = entry.get("earlier")
                if earlier is not None:
                    earlier = FileRecord(rec.path, earlier["size"], earlier["sha256"])
            except (TypeError, KeyError, AttributeError):
                raise ValueError(f"{where} must hold path, size and sha256") from None
            for r in (rec, earlier) if earlier else (rec,):
                if (isinstance(r.size, bool) or not isinstance(r.size, int) or r.size < 0
                        or not isinstance(r.sha256, str) or not re.fullmatch(r"[0-9a-f]{64}", r.sha256)):  # fmt: skip
                    raise ValueError(f"{where} has a bad size or sha256")
            m._files[rec.path] = rec
            if earlier is not None:
                m._earlier[rec.path] = earlier
        return m

    def save(self) -> Path:
        """Write the manifest atomically; returns its path."""
        files = []
        for rel, rec in self._files.items():
            entry = dict(path=rel, size=rec.size, sha256=rec.sha256)
            if rel in self._earlier:
                e = self._earlier[rel]
                entry["earlier"] = dict(size=e.size, sha256=e.sha256)
            files.append(entry)
        # One file per line: readable, and small enough to rewrite after every file.
        lines = ",\n".join(json.dumps(f, separators=(",", ":")) for f in files)
        text = f'{{"format": "{_FORMAT}", "files": [\n{lines}\n]}}\n'
        return write_text_atomic(self.path, text)

    def _relative(self, path: str | os.PathLike) -> str | None:
        """``path`` relative to root (as spelled, links not resolved), or None outside it."""
        base = os.path.abspath(self.root)
        p = os.path.abspath(path)
        if os.path.commonpath([base, p]) != base or p == base:
            return None
        return Path(os.path.relpath(p, base)).as_posix()

    def record(
        self, path: str | os.PathLike, content: str | os.PathLike | None = None
    ) -> FileRecord:
        """Record the file at ``path`` (relative to root, or absolute inside it) with the content
        of the file ``content`` (default: the file at ``path`` as it is now). Does not save.

        Raises:
            ValueError: ``path`` does not lie inside root.
        """
        p = Path(path)
        rel = self._relative(p) if p.is_absolute() else _check_rel(_rel(p), "path")
        if rel is None:
            raise ValueError(f"path must lie inside {self.root}, got {path}")
        rec = FileRecord.of(rel, content if content is not None else self.root / rel)
        old = self._files.get(rel)
        if old is not None and old != rec:
            self._earlier[rel] = old
        self._files[rel] = rec
        return rec

    def forget(self, path: str | os.PathLike) -> None:
        """Drop ``path``'s record (no error when there is none). Does not save."""
        rel = _rel(path)
        self._files.pop(rel, None)
        self._earlier.pop(rel, None)

    def status(self, path: str | os.PathLike) -> str:
        """What the file at ``path`` (relative to root) is now: ``"ours"`` (listed, same size and
        checksum), ``"changed"`` (listed, different now, or not a regular file), ``"missing"``
        (listed, gone), ``"link"`` (it, or a folder on the way, is a symbolic link) or
        ``"unlisted"``."""
        rel = _rel(path)
        here = self.root
        for part in rel.split("/"):
            here = here / part
            try:
                st = here.lstat()
            except (FileNotFoundError, NotADirectoryError):
                return "missing" if rel in self._files else "unlisted"
            if stat.S_ISLNK(st.st_mode):
                return "link"
        if rel not in self._files:
            return "unlisted"
        if not stat.S_ISREG(st.st_mode):
            return "changed"
        known = [r for r in (self._files[rel], self._earlier.get(rel)) if r is not None]
        if all(r.size != st.st_size for r in known):
            return "changed"
        try:
            now = FileRecord.of(rel, here)
        except FileNotFoundError:  # removed meanwhile (another rank of this run)
            return "missing"
        return "ours" if now in known else "changed"

    def remove_unchanged(
        self, select: Callable[[str], bool] | None = None
    ) -> tuple[list[str], list[str]]:
        """Remove the listed files that are still ours (``select(path)`` true, default all),
        forget them and those gone, then remove the output folders left empty, and save.

        Returns:
            (removed, kept): relative paths; kept are listed files that changed since, or that a
            symbolic link leads to (never followed).
        """
        removed, kept = [], []
        for rel in list(self._files):
            if select is not None and not select(rel):
                continue
            s = self.status(rel)
            if s == "ours":
                (self.root / rel).unlink()
                removed.append(rel)
            if s in ("ours", "missing"):
                self.forget(rel)
            elif s in ("changed", "link"):
                kept.append(rel)
        _remove_empty_output_folders(self.root)
        self.save()
        return removed, kept


def _remove_empty_output_folders(root: Path) -> None:
    found = [rel for rel, e in _outputs_in(root) if e.is_dir(follow_symlinks=False)]
    for rel in sorted(found, key=lambda r: r.count("/"), reverse=True):
        with contextlib.suppress(OSError):  # a folder that still holds files stays
            (root / rel).rmdir()


@contextlib.contextmanager
def recording(root: str | os.PathLike, *, adopt: Iterable[str] = ()) -> Iterator[Manifest]:
    """Record every file written into ``root`` while the block runs, in its manifest.

    The manifest in ``root`` (a new one if there is none) is extended by every file written
    atomically (:func:`vecsketch.atomic.on_written`) into ``root`` or below, and saved before the
    file is renamed into place. Files outside ``root`` are not recorded. Entries of files that
    are gone are dropped at the start.

    Args:
        root: the output folder.
        adopt: paths (relative to ``root``) to record as they are now, e.g. a pre-manifest run's
            :func:`named_files`, so that they count as ours from now on.
    Yields:
        the live :class:`Manifest`.
    """
    manifest = Manifest.load(root) or Manifest(root)
    changed = False
    for rec in manifest:
        if manifest.status(rec.path) == "missing":
            manifest.forget(rec.path)
            changed = True
    for rel in adopt:
        manifest.record(rel)
        changed = True
    if changed:
        manifest.save()

    def written(path: Path, content: Path) -> None:
        rel = manifest._relative(path)
        if rel is None or rel == MANIFEST_NAME:  # the manifest's own saves come here too
            return
        manifest.record(rel, content)
        manifest.save()

    with on_written(written):
        yield manifest


# ------------------------------------------------------------------------------------- survey


@dataclasses.dataclass
class Survey:
    """An output folder's files, sorted by whose they are (relative POSIX paths).

    Attributes:
        folder: the folder.
        manifest: its :class:`Manifest`, None when it has none.
        ours: files a vecsketch run wrote there, unchanged since (the manifest file included).
        foreign: files at output names that vecsketch did not write, or that changed since.
        links: symbolic links at output names (files or folders): never followed.
        legacy: True when there is no manifest but a run's result or checkpoints: ``ours`` then
            holds every file at an output name (the rule before manifests).
    """

    folder: Path
    manifest: Manifest | None
    ours: list[str]
    foreign: list[str]
    links: list[str]
    legacy: bool

    @property
    def earlier_run(self) -> bool:
        """Whether the folder holds files of an earlier run (the manifest alone is not one)."""
        return any(rel != MANIFEST_NAME for rel in self.ours)


def survey(folder: str | os.PathLike) -> Survey:
    """Sort ``folder``'s files at output names into ours, not ours, and links (:class:`Survey`).

    Raises:
        ValueError: the manifest is damaged (:meth:`Manifest.load`).
    """
    folder = Path(folder)
    links = _links(folder)
    manifest = Manifest.load(folder)
    named = named_files(folder)
    if manifest is None:
        legacy = any(rel in ("sketch.npz", "atlas.pt") or rel.startswith(f"{CHECKPOINTS}/")
                     for rel in named)  # fmt: skip
        foreign = [] if legacy else sorted(named)
        return Survey(folder, None, named if legacy else [], foreign, sorted(links), legacy)
    ours, foreign = [], []
    for rec in manifest:
        s = manifest.status(rec.path)
        if s == "ours":
            ours.append(rec.path)
        elif s == "changed":
            foreign.append(rec.path)
        elif s == "link" and rec.path not in links:
            links.append(rec.path)
    ours.append(MANIFEST_NAME)
    foreign += [rel for rel in named if rel not in manifest and rel != MANIFEST_NAME]
    return Survey(folder, manifest, ours, sorted(foreign), sorted(links), False)


def input_clashes(
    folder: str | os.PathLike,
    inputs: Mapping[str, str | os.PathLike | None],
    manifest: Manifest | None = None,
) -> list[tuple[str, str]]:
    """The inputs that a run into ``folder`` would overwrite or remove.

    An input clashes when it (a file), or a file of it (a folder: frames, masks), lies in
    ``folder`` at an output name or at a path ``manifest`` lists, or when it is a folder that a
    run writes into (``folder`` itself, ``png/``, ...). Paths are compared after resolving links.

    Args:
        folder: the output folder.
        inputs: {name: path} of the run's inputs (None values are skipped), e.g.
            ``{"the clip": "o/input.mp4", "--masks": None}``.
        manifest: the folder's manifest, if any.
    Returns:
        [(name, path relative to folder), ...]: one entry per clashing file or folder.
    """
    if not isinstance(inputs, Mapping):
        raise TypeError(f"inputs must be a mapping of name -> path, got {describe(inputs)}")
    root = Path(folder).resolve()
    found = []
    for name, path in inputs.items():
        if path is None:
            continue
        p = Path(path)
        if not p.exists():
            continue  # the command's own checks report a missing input
        r = p.resolve()
        if p.is_dir():
            if r == root or (root in r.parents and _is_output_dir(r.relative_to(root).as_posix())):
                found.append((name, r.relative_to(root).as_posix() + "/" if r != root else "./"))
                continue
            files = sorted(c.resolve() for c in p.iterdir() if c.is_file())
        else:
            files = [r]
        for f in files:
            if root not in f.parents:
                continue
            rel = f.relative_to(root).as_posix()
            if (
                is_output_name(rel)
                or rel == LOCK_NAME
                or (manifest is not None and rel in manifest)
            ):
                found.append((name, rel))
    return found


# --------------------------------------------------------------------------------------- lock


class FolderInUse(OSError):
    """Another run holds the folder's lock; ``holder`` is what it wrote in the lock file
    (``pid``, ``started`` as seconds since the epoch, ``host``; empty when it was unreadable)."""

    def __init__(self, folder: Path, holder: dict) -> None:
        self.folder, self.holder = folder, holder
        super().__init__(errno.EBUSY, f"{folder} is in use by another vecsketch run "
                         f"({describe_holder(holder)})")  # fmt: skip

    def __str__(self) -> str:
        return str(self.args[1])


def describe_holder(holder: dict) -> str:
    """``pid 123, started 2025-01-02 10:11:12`` (and ``on HOST`` when another machine's)."""
    pid = holder.get("pid")
    if not isinstance(pid, int):
        return "pid unknown: it is just starting"
    text = f"pid {pid}"
    started = holder.get("started")
    if isinstance(started, (int, float)) and not isinstance(started, bool):
        text += f", started {time.strftime('%Y-%m-%d %H:%M:%S', time.localtime(started))}"
    host = holder.get("host")
    if isinstance(host, str) and host and host != socket.gethostname():
        text += f" on {host}"
    return text


def _no_flock(exc: OSError) -> bool:
    """Whether ``exc`` says the file system has no flock (some network file systems)."""
    return exc.errno in {errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOTSUP, errno.ENOSYS, errno.EINVAL}


class FolderLock:
    """An exclusive lock on a folder, ``folder/.vecsketch.lock``: one run per folder.

    :meth:`acquire` takes it or raises :class:`FolderInUse` naming the holder's pid and start
    time (without changing anything). The kernel releases an ``fcntl.flock`` lock when its
    process ends, so the lock of a killed run is taken over: :attr:`taken_over` then holds what
    that run had written. :meth:`release` (or leaving the ``with`` block) removes the file. On
    a system or file system without ``flock`` the pid in the file decides (a live pid holds).

    Args:
        folder: the folder (it must exist).
    """

    def __init__(self, folder: str | os.PathLike) -> None:
        self.folder = Path(folder)
        self.path = self.folder / LOCK_NAME
        self.taken_over: dict | None = None
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        """Whether this object holds the lock."""
        return self._fd is not None

    def _read(self, fd: int) -> dict:
        os.lseek(fd, 0, os.SEEK_SET)
        try:
            doc = json.loads(os.read(fd, 4096).decode("utf-8"))
        except (UnicodeDecodeError, ValueError):
            return {}
        return doc if isinstance(doc, dict) else {}

    def acquire(self) -> FolderLock:
        """Take the lock; returns self.

        Raises:
            FolderInUse: another process holds it.
            OSError: the lock file cannot be made (a read-only folder; a symbolic link there).
        """
        if self._fd is not None:
            raise RuntimeError(f"{self.path} is already held by this FolderLock")
        flags = os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)
        while True:
            fd = os.open(self.path, flags, 0o644)
            try:
                locked = self._lock(fd)
            except BaseException:
                os.close(fd)
                raise
            if not locked:
                holder = self._read(fd)
                os.close(fd)
                raise FolderInUse(self.folder, holder)
            # A run that was releasing may have removed the file after we opened it: then the
            # lock we hold is on a file no one else sees; start again with the one at the path.
            try:
                same = os.path.samestat(os.fstat(fd), os.lstat(self.path))
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        previous = self._read(fd)
        self.taken_over = previous or None
        me = dict(pid=os.getpid(), started=time.time(), host=socket.gethostname())
        os.ftruncate(fd, 0)
        os.lseek(fd, 0, os.SEEK_SET)
        os.write(fd, (json.dumps(me) + "\n").encode("utf-8"))
        self._fd = fd
        return self

    def _lock(self, fd: int) -> bool:
        try:
            import fcntl
        except ImportError:  # pragma: no cover - not POSIX
            return self._pid_rule(fd)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return False
        except OSError as exc:
            if _no_flock(exc):
                return self._pid_rule(fd)
            raise
        return True

    def _pid_rule(self, fd: int) -> bool:
        holder = self._read(fd)
        pid = holder.get("pid")
        if not isinstance(pid, int) or pid == os.getpid():
            return True
        if holder.get("host") not in (None, socket.gethostname()):
            return False  # another machine's run: its pid says nothing here
        return not _process_alive(pid)

    def release(self) -> None:
        """Remove the lock file and release the lock (nothing when not held)."""
        if self._fd is None:
            return
        fd, self._fd = self._fd, None
        try:
            # Removed while still locked: a run waiting on this file then finds it gone and
            # takes a new one (see acquire), never the same lock as a third run.
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self.path)
        finally:
            os.close(fd)

    def __enter__(self) -> FolderLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()
