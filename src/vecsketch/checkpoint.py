"""Crash-safe, checksummed checkpoint files for long jobs (atlas training, sketch optimisation).

Files are written to a temporary name and renamed into place (:mod:`vecsketch.atomic`), so an
interruption while saving never leaves a truncated checkpoint behind, and read with
``torch.load(weights_only=True)`` so that loading a file never executes code from it.

A checkpoint file is ``torch.save({"format": "vecsketch.checkpoint/2", "sha256": HEX,
"payload": BYTES})``: ``BYTES`` is ``torch.save(state)`` as a 1-D uint8 tensor and ``HEX`` its
SHA-256. ``torch.load`` does not check the zip's CRCs, so without the digest a flipped bit inside
a tensor would load silently as a wrong number. :func:`load_checkpoint` refuses a file whose digest
does not match. Files written before the digest existed (a bare ``torch.save(state)``) still
load, unchecked.
"""

from __future__ import annotations

import hashlib
import io
import os
import re
from collections.abc import Collection, Mapping
from pathlib import Path
from typing import Any

import torch

from vecsketch._file_errors import describe_content, torch_error_text
from vecsketch.atomic import atomic_target

__all__ = [
    "FORMAT",
    "save_checkpoint",
    "load_checkpoint",
    "check_resumable",
    "clip_fingerprint",
    "input_fingerprint",
    "check_same_input",
]

#: The ``format`` field of a checksummed checkpoint file.
FORMAT = "vecsketch.checkpoint/2"
_FORMAT_PREFIX = "vecsketch.checkpoint/"
_WRAPPER_KEYS = ("format", "sha256", "payload")
_HEX64 = re.compile(r"^[0-9a-f]{64}$")


def save_checkpoint(path: str | os.PathLike, state: dict[str, Any]) -> Path:
    """Atomically write ``state`` (tensors, numbers, strings, lists, dicts) to ``path``.

    The file carries the SHA-256 of the serialised state, checked by :func:`load_checkpoint`.
    """
    path = Path(path)
    buf = io.BytesIO()
    torch.save(state, buf)
    payload = buf.getvalue()
    # A uint8 tensor, not bytes: pickle protocol 2 would store bytes as a latin-1 string.
    data = torch.frombuffer(bytearray(payload), dtype=torch.uint8)
    wrapper = {"format": FORMAT, "sha256": hashlib.sha256(payload).hexdigest(), "payload": data}
    with atomic_target(path) as tmp:
        torch.save(wrapper, tmp)
    return path


def _damaged(path: Path, what: str) -> ValueError:
    return ValueError(f"checkpoint {path} is corrupted: {what}; delete it or restore it")


def _torch_load(source: Path | io.BytesIO, path: Path, map_location: Any) -> Any:
    # Only torch's reader runs inside the try, so whatever it raises (EOFError, KeyError,
    # UnpicklingError, RuntimeError from the zip reader...) is about the file's contents.
    try:
        return torch.load(source, map_location=map_location, weights_only=True)
    except Exception as exc:
        if isinstance(source, io.BytesIO):  # the payload passed its checksum: not damage
            raise ValueError(f"cannot read checkpoint {path}: {torch_error_text(exc)}") from exc
        reason = describe_content(path, "checkpoint") or (
            f"it is damaged or not a checkpoint ({torch_error_text(exc)})"
        )
        raise ValueError(
            f"cannot read checkpoint {path}: {reason}; expected a file written by "
            "vecsketch.checkpoint.save_checkpoint (delete it or restore it)"
        ) from exc


def _is_wrapper(obj: Any) -> bool:
    # Any one of the three keys marks a checksummed file, so one flipped byte in a key name is
    # seen as damage instead of being returned as a state without its checksum.
    if not isinstance(obj, dict):
        return False
    fmt = obj.get("format")
    return (isinstance(fmt, str) and fmt.startswith(_FORMAT_PREFIX)) or any(
        k in obj for k in _WRAPPER_KEYS[1:]
    )


def load_checkpoint(path: str | os.PathLike, map_location: Any = "cpu") -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_checkpoint` without executing any code.

    Args:
        path: the checkpoint file.
        map_location: as in ``torch.load`` (where the tensors go).

    Returns:
        The ``state`` that was saved.

    Raises:
        FileNotFoundError: no such file.
        ValueError: the file is empty, truncated, not a checkpoint, or its checksum does not
            match the contents (one line naming the file and what is wrong).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    outer = _torch_load(path, path, "cpu")
    if not _is_wrapper(outer):  # written before checkpoints carried a checksum
        cpu = map_location is None or str(map_location) == "cpu"
        return _state(path, outer if cpu else _torch_load(path, path, map_location))
    fmt = outer.get("format")
    if isinstance(fmt, str) and fmt.startswith(_FORMAT_PREFIX) and fmt != FORMAT:
        raise ValueError(
            f"cannot read checkpoint {path}: its format is {fmt!r}, this vecsketch reads {FORMAT!r}"
            " (written by a newer version?)"
        )
    if set(outer) != set(_WRAPPER_KEYS) or fmt != FORMAT:
        raise _damaged(path, f"its header is damaged (keys {sorted(map(str, outer))})")
    digest, data = outer["sha256"], outer["payload"]
    if not (isinstance(digest, str) and _HEX64.match(digest)) or not (
        isinstance(data, torch.Tensor) and data.dtype == torch.uint8 and data.dim() == 1
    ):
        raise _damaged(path, "its checksum or payload field is damaged")
    payload = data.numpy().tobytes()
    if hashlib.sha256(payload).hexdigest() != digest:
        raise _damaged(path, "its checksum does not match (the file was changed or damaged)")
    return _state(path, _torch_load(io.BytesIO(payload), path, map_location))


def _state(path: Path, state: Any) -> dict[str, Any]:
    if not isinstance(state, dict):  # save_checkpoint only writes dicts
        raise ValueError(
            f"cannot read checkpoint {path}: it holds a {type(state).__name__}, expected a dict"
        )
    return state


# ---------------------------------------------------------------------------------- resuming


def check_resumable(
    path: str | os.PathLike,
    saved: Mapping[str, Any],
    now: Mapping[str, Any],
    *,
    may_change: Collection[str] = (),
    also: str = "",
    defaults: Mapping[str, Any] | None = None,
) -> None:
    """The one check of a resumed run's settings: raise ``ValueError`` naming every setting
    that differs between ``saved`` (the checkpoint's) and ``now`` (this run's), except those in
    ``may_change`` (budgets and display; ``also`` adds words to what may change).

    ``defaults`` (setting -> default value): a setting that ``saved`` lacks is read as its
    default. A checkpoint written before a setting existed ran as that setting's default (a new
    setting's default keeps the old behaviour), so it resumes as long as ``now`` leaves it there.

    Example:
        >>> from vecsketch.checkpoint import check_resumable
        >>> check_resumable("sketch.pt", {"steps": 5, "seed": 0}, {"steps": 9, "seed": 0},
        ...                 may_change=("steps",))          # only a budget changed: fine
        >>> try:
        ...     check_resumable("sketch.pt", {"seed": 0}, {"seed": 1})
        ... except ValueError as e:
        ...     print(e)
        cannot resume from sketch.pt: settings changed (['seed']); only [] may change
        >>> check_resumable("sketch.pt", {"seed": 0}, {"seed": 0, "lifetimes": False},
        ...                 defaults={"lifetimes": False})  # saved before 'lifetimes' existed
    """
    if defaults:
        saved = {**{k: v for k, v in defaults.items() if k not in saved}, **saved}
    changed = sorted(k for k in set(saved) | set(now)
                     if k not in may_change and saved.get(k) != now.get(k))  # fmt: skip
    if changed:
        raise ValueError(f"cannot resume from {path}: settings changed ({changed}); only "
                         f"{list(may_change)}{also} may change")  # fmt: skip


def _digest(x: torch.Tensor) -> str:
    return hashlib.sha256(x.contiguous().numpy().tobytes()).hexdigest()[:16]


def _frames8(frames: torch.Tensor) -> torch.Tensor:
    # 8 bits per channel: what a video file holds, so the same clip read twice (or on another
    # device, in another dtype) has one fingerprint.
    return (frames.detach().to("cpu", torch.float64).clamp(0, 1) * 255 + 0.5).floor().to(torch.uint8)


def clip_fingerprint(clip: Any) -> str:
    """SHA-256 (first 16 hex digits) of the clip's frames quantised to 8 bits, and its masks.

    Example:
        >>> from vecsketch.checkpoint import clip_fingerprint
        >>> from vecsketch.data import synthetic_clip
        >>> a, b = synthetic_clip(frames=2, size=16), synthetic_clip(frames=2, size=16, seed=1)
        >>> clip_fingerprint(a) == clip_fingerprint(a), clip_fingerprint(a) == clip_fingerprint(b)
        (True, False)
    """
    h = hashlib.sha256()
    h.update(_frames8(clip.frames).numpy().tobytes())
    if clip.masks is not None:
        h.update(clip.masks.detach().cpu().numpy().tobytes())
    return h.hexdigest()[:16]


def input_fingerprint(clip: Any) -> dict[str, Any]:
    """What a run was made from, part by part (so that a resume can say what differs): the
    frame count and size, a digest of the frames (8 bits per channel) and of the masks (None
    without). Crop and ``--size`` show in both.

    Example:
        >>> from vecsketch.checkpoint import input_fingerprint
        >>> from vecsketch.data import synthetic_clip
        >>> fp = input_fingerprint(synthetic_clip(frames=2, size=16))
        >>> sorted(fp), fp["shape"]
        (['frames', 'masks', 'shape'], [2, 16, 16])
    """
    T, _, H, W = clip.frames.shape
    masks = None if clip.masks is None else _digest(clip.masks.detach().cpu())
    return {"shape": [int(T), int(H), int(W)], "frames": _digest(_frames8(clip.frames)),
            "masks": masks}  # fmt: skip


def check_same_input(path: str | os.PathLike, saved: Mapping[str, Any] | None,
                     now: Mapping[str, Any]) -> None:  # fmt: skip
    """Raise ``ValueError`` naming what differs between the input a checkpoint was made from
    (``saved``, an :func:`input_fingerprint`; None for checkpoints older than fingerprints,
    which are taken as they are) and this run's (``now``).

    Example:
        >>> from vecsketch.checkpoint import check_same_input
        >>> fp = {"shape": [2, 16, 16], "frames": "ab", "masks": None}
        >>> try:
        ...     check_same_input("sketch.pt", fp, dict(fp, masks="cd"))
        ... except ValueError as e:
        ...     print(e)
        cannot resume from sketch.pt: it was made from the same frames without masks, this run has masks; resume with the same clip, masks, crop and size, or start afresh
    """
    if saved is None:
        return
    if list(saved.get("shape", [])) != list(now["shape"]):
        t0, h0, w0 = saved.get("shape", ["?"] * 3)
        t1, h1, w1 = now["shape"]
        what = f"{t0} frames of {w0}x{h0}, this run's clip is {t1} frames of {w1}x{h1}"
    elif saved.get("frames") != now["frames"]:
        what = "other frames (same count and size: another clip, crop or frame range)"
    elif saved.get("masks") != now["masks"]:
        if saved.get("masks") is None:
            what = "the same frames without masks, this run has masks"
        elif now["masks"] is None:
            what = "the same frames with masks, this run has none"
        else:
            what = "the same frames with other masks"
    else:
        return
    raise ValueError(f"cannot resume from {path}: it was made from {what}; resume with the same "
                     "clip, masks, crop and size, or start afresh")  # fmt: skip
