"""Read the tensors of a TorchScript archive without TorchScript and without running its code.

OpenAI distributes CLIP as TorchScript archives (``RN50.pt`` ...): zip files holding
``<name>/code/...`` (Python-like source that ``torch.jit.load`` would compile and run),
``<name>/data.pkl`` (a pickle of the module tree), ``<name>/constants.pkl`` and the raw tensor
storages ``<name>/data/<key>``. Loading such a file with ``torch.jit.load`` (or an ordinary
unpickler) would execute whatever the archive contains.

Here only ``data.pkl`` is read, with a restricted unpickler:

* ``find_class`` resolves a fixed allowlist (tensor rebuild functions, storage types,
  ``collections.OrderedDict``, the TorchScript list/type-tag helpers) to *our own* inert
  implementations; module classes (``__torch__.*``) become placeholder objects that only
  record their attribute dict. Any other global is refused with :class:`UnsafeCheckpointError`.
* ``persistent_load`` maps a storage reference to the bytes of ``data/<key>`` in the zip.

Nothing from the archive is imported, compiled or called, and ``code/`` is never opened.
"""

from __future__ import annotations

import io
import os
import pickle
import re
import zipfile
import zlib
from collections import OrderedDict
from pathlib import Path
from typing import Any

import torch


class UnsafeCheckpointError(ValueError):
    """A weights file asked for something other than plain tensors and containers.

    Raised instead of loading: the file may try to execute code (a crafted pickle), or holds
    pickled Python objects (e.g. a whole ``nn.Module``) that can only be restored by running
    code from it.
    """


_STORAGE_DTYPES: dict[str, torch.dtype] = {
    "FloatStorage": torch.float32,
    "HalfStorage": torch.float16,
    "BFloat16Storage": torch.bfloat16,
    "DoubleStorage": torch.float64,
    "LongStorage": torch.int64,
    "IntStorage": torch.int32,
    "ShortStorage": torch.int16,
    "CharStorage": torch.int8,
    "ByteStorage": torch.uint8,
    "BoolStorage": torch.bool,
}

_STORAGE_KEY = re.compile(r"^[A-Za-z0-9_]+$")


class _StorageType:
    """Stands in for ``torch.<X>Storage`` in the pickle: only carries the dtype."""

    def __init__(self, name: str, dtype: torch.dtype) -> None:
        self.name = name
        self.dtype = dtype


class ScriptObject:
    """Inert placeholder for a pickled TorchScript object (``__torch__.*`` class).

    ``qualname`` is the class name from the archive; ``state`` is what the pickle passed to
    BUILD (for modules: a dict of attribute name -> value). No method of the original class
    exists here, so nothing from the archive can run.
    """

    qualname = "__torch__"

    def __init__(self, *args: Any) -> None:
        self.args = args
        self.state: Any = None

    def __setstate__(self, state: Any) -> None:
        self.state = state

    def __repr__(self) -> str:
        return f"<ScriptObject {self.qualname}>"


_PLACEHOLDERS: dict[str, type[ScriptObject]] = {}


def _placeholder(qualname: str) -> type[ScriptObject]:
    cls = _PLACEHOLDERS.get(qualname)
    if cls is None:
        cls = type("ScriptObject", (ScriptObject,), {"qualname": qualname})
        _PLACEHOLDERS[qualname] = cls
    return cls


def _identity(value: Any, *_ignored: Any) -> Any:
    # torch.jit._pickle.build_intlist(data) / restore_type_tag(value, type_str): the data is
    # already the container; the type tag only matters to TorchScript.
    return value


class _ArchiveUnpickler(pickle.Unpickler):
    def __init__(self, data: bytes, archive: zipfile.ZipFile, prefix: str, source: str) -> None:
        super().__init__(io.BytesIO(data))
        self._zip = archive
        self._prefix = prefix
        self._source = source
        self._members = set(archive.namelist())
        self._storages: dict[str, torch.Tensor] = {}

    # -- globals ----------------------------------------------------------------------------
    def find_class(self, module: str, name: str) -> Any:
        if module == "__torch__" or module.startswith("__torch__."):
            return _placeholder(f"{module}.{name}")
        if module == "torch" and name in _STORAGE_DTYPES:
            return _StorageType(name, _STORAGE_DTYPES[name])
        if module == "torch._utils" and name == "_rebuild_tensor_v2":
            return self._rebuild_tensor
        if module == "torch._utils" and name == "_rebuild_parameter":
            return _rebuild_parameter
        if module == "collections" and name == "OrderedDict":
            return OrderedDict
        if module == "torch.jit._pickle" and (
            name == "restore_type_tag" or (name.startswith("build_") and name.endswith("list"))
        ):
            return _identity
        raise UnsafeCheckpointError(
            f"refusing to load {self._source}: its data.pkl asks for the global "
            f"{module}.{name}, which is not a tensor-rebuild function, storage type or "
            "TorchScript module class. The file may try to run code; it was not loaded."
        )

    # -- storages ---------------------------------------------------------------------------
    def persistent_load(self, pid: Any) -> torch.Tensor:
        if not (isinstance(pid, tuple) and len(pid) == 5 and pid[0] == "storage"):
            raise UnsafeCheckpointError(
                f"refusing to load {self._source}: unexpected persistent id {pid!r}"
            )
        _, storage_type, key, _location, numel = pid
        if not isinstance(storage_type, _StorageType):
            raise UnsafeCheckpointError(f"{self._source}: storage type {storage_type!r} unknown")
        if not (isinstance(key, str) and _STORAGE_KEY.match(key)) or not isinstance(numel, int):
            raise UnsafeCheckpointError(f"{self._source}: malformed storage reference {pid!r}")
        cached = self._storages.get(key)
        if cached is not None:
            return cached
        member = f"{self._prefix}data/{key}"
        if member not in self._members:
            raise ValueError(f"{self._source} is truncated: storage {member} is missing")
        raw = bytearray(self._zip.read(member))
        itemsize = torch.empty((), dtype=storage_type.dtype).element_size()
        if len(raw) < numel * itemsize:
            raise ValueError(
                f"{self._source}: storage {member} holds {len(raw)} bytes, "
                f"expected {numel * itemsize}"
            )
        if numel:
            flat = torch.frombuffer(raw, dtype=storage_type.dtype, count=numel)
        else:  # frombuffer refuses empty buffers
            flat = torch.empty(0, dtype=storage_type.dtype)
        self._storages[key] = flat
        return flat

    def _rebuild_tensor(
        self,
        storage: torch.Tensor,
        offset: int,
        size: tuple[int, ...],
        stride: tuple[int, ...],
        requires_grad: bool = False,
        backward_hooks: Any = None,
        metadata: Any = None,
    ) -> torch.Tensor:
        if not isinstance(storage, torch.Tensor):
            raise UnsafeCheckpointError(f"{self._source}: tensor without a storage")
        size, stride = tuple(size), tuple(stride)
        ints = (offset, *size, *stride)
        if len(size) != len(stride) or not all(isinstance(v, int) and v >= 0 for v in ints):
            raise ValueError(f"{self._source}: malformed tensor size {size} / stride {stride}")
        # Bounds check here, so a malformed archive fails clearly instead of inside as_strided.
        if all(size):
            last = offset + sum((n - 1) * s for n, s in zip(size, stride, strict=True))
            if last >= storage.numel():
                raise ValueError(
                    f"{self._source}: tensor of size {size} at offset {offset} overruns its "
                    f"storage of {storage.numel()} elements"
                )
            return storage.as_strided(size, stride, offset)
        return torch.empty(size, dtype=storage.dtype)


def _rebuild_parameter(data: Any, requires_grad: bool = False, backward_hooks: Any = None) -> Any:
    return data  # parameters are just their tensors here


def is_torchscript_archive(path: str | os.PathLike) -> bool:
    """True when ``path`` is a zip in the TorchScript layout (``constants.pkl`` or ``code/``).

    Checked before anything else touches the file: ``torch.load`` would hand such an archive to
    ``torch.jit.load``. Decided from the archive's contents, never from the file's name: the
    members are looked at relative to the archive's top folder, which ``torch.save`` and
    ``torch.jit.save`` both name after the file (a state dict saved as ``code.pt`` holds
    ``code/data.pkl``; a TorchScript archive ``code.pt`` holds ``code/code/...``). A damaged zip
    is not one (``torch.load`` then reports the damage).
    """
    try:
        if not zipfile.is_zipfile(path):
            return False
        with zipfile.ZipFile(path) as zf:
            names = zf.namelist()
    except (zipfile.BadZipFile, OSError, EOFError):
        return False
    members = set(names)
    tops = {n.split("/", 1)[0] for n in names if n.count("/") == 1 and n.endswith("/data.pkl")}
    return any(
        f"{top}/constants.pkl" in members or any(n.startswith(f"{top}/code/") for n in names)
        for top in tops
    )


def _collect(obj: Any, prefix: str, out: dict[str, torch.Tensor], seen: set[int]) -> None:
    # Walk placeholder objects (modules) by attribute name; tensors become dotted keys.
    if id(obj) in seen:
        return
    seen.add(id(obj))
    state = obj.state if isinstance(obj, ScriptObject) else obj
    if not isinstance(state, dict):
        return
    for key, value in state.items():
        if not isinstance(key, str):
            continue
        if isinstance(value, torch.Tensor):
            out[prefix + key] = value
        elif isinstance(value, ScriptObject):
            _collect(value, f"{prefix}{key}.", out, seen)


def read_torchscript_state_dict(path: str | os.PathLike) -> dict[str, torch.Tensor]:
    """All parameters and buffers of a TorchScript archive, by dotted name, without TorchScript.

    Args:
        path: a ``.pt`` archive written by ``torch.jit.save`` (e.g. OpenAI's ``RN101.pt``).

    Returns:
        ``{name: tensor}`` on the CPU in the stored dtype (fp16 for the OpenAI files), with the
        names a ``state_dict()`` of the original module would have, e.g.
        ``"visual.conv1.weight"``, ``"logit_scale"``.

    Raises:
        UnsafeCheckpointError: the pickle refers to anything outside the allowlist.
        ValueError: not a TorchScript archive, or truncated / malformed.

    Example:
        >>> from vecsketch.clip import read_torchscript_state_dict
        >>> sd = read_torchscript_state_dict("~/.cache/clip/RN101.pt")  # doctest: +SKIP
        >>> sd["visual.conv1.weight"].shape  # doctest: +SKIP
        torch.Size([32, 3, 3, 3])
    """
    path = Path(path).expanduser()
    source = str(path)
    if not zipfile.is_zipfile(path):
        raise ValueError(f"{source} is not a TorchScript archive (not a zip file)")
    try:
        return _read_archive(path, source)
    except (zipfile.BadZipFile, zlib.error, EOFError, OSError) as exc:  # a damaged zip
        raise ValueError(f"{source} is a damaged zip archive: {exc}") from exc


def _read_archive(path: Path, source: str) -> dict[str, torch.Tensor]:
    with zipfile.ZipFile(path) as zf:
        pickles = [n for n in zf.namelist() if n == "data.pkl" or n.endswith("/data.pkl")]
        # The archive's own top folder; nested data.pkl files (if any) are not the model.
        pickles.sort(key=lambda n: n.count("/"))
        if not pickles:
            raise ValueError(f"{source} has no data.pkl: not a TorchScript archive")
        member = pickles[0]
        prefix = member[: -len("data.pkl")]
        order = f"{prefix}byteorder"
        if order in zf.namelist() and zf.read(order).strip() not in (b"little", b""):
            raise ValueError(f"{source} was written on a big-endian machine; not supported")
        unpickler = _ArchiveUnpickler(zf.read(member), zf, prefix, source)
        try:
            root = unpickler.load()
        except (UnsafeCheckpointError, ValueError):
            raise
        except Exception as exc:  # truncated or corrupted pickle stream
            raise ValueError(f"cannot read {member} in {source}: {exc}") from exc
    tensors: dict[str, torch.Tensor] = {}
    _collect(root, "", tensors, set())
    if not tensors:
        raise ValueError(f"{source}: its data.pkl holds no tensors")
    return tensors
