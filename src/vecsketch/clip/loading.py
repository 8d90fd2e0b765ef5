"""Build CLIP visual towers and load published or user-provided weights, never running code.

Weight files are found in this order (:func:`resolve_weights_path`): the ``path`` argument,
else the ``VECSKETCH_CLIP_WEIGHTS`` environment variable (a file, or a folder holding the
published file names), else the folder OpenAI's ``clip`` package downloads to,
``~/.cache/clip``. Nothing is ever downloaded.

Accepted formats: OpenAI's TorchScript archives (read by :mod:`vecsketch.clip.archive` without
TorchScript), and ``torch.save``-d state dicts read with ``torch.load(weights_only=True)``: full
CLIP models (``visual.*`` keys; text-tower keys are ignored), visual towers alone (no prefix),
and open_clip checkpoints (``{"state_dict": {"module.visual....": ...}}``). The architecture is
inferred from the key names and shapes.
"""

from __future__ import annotations

import math
import os
import pickle
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from .._file_errors import describe_content, torch_error_text
from .archive import UnsafeCheckpointError, is_torchscript_archive, read_torchscript_state_dict
from .resnet import RESNET_CONFIGS, ModifiedResNet
from .tower import VisualTower
from .vit import VIT_CONFIGS, VisionTransformer

#: Names accepted by :func:`create_visual` and by ``load_visual(name=...)``.
MODEL_NAMES: tuple[str, ...] = ("RN50", "RN101", "ViT-B/32", "ViT-B/16")
#: Environment variable naming a weights file or a folder of published weight files.
WEIGHTS_ENV_VAR = "VECSKETCH_CLIP_WEIGHTS"
#: File names OpenAI publishes (and ``clip.load`` caches) for each architecture.
PUBLISHED_FILES: dict[str, str] = {
    "RN50": "RN50.pt",
    "RN101": "RN101.pt",
    "ViT-B/32": "ViT-B-32.pt",
    "ViT-B/16": "ViT-B-16.pt",
}


def _check_name(name: object, argument: str = "name") -> str:
    if not isinstance(name, str) or name not in MODEL_NAMES:
        raise ValueError(
            f"{argument} must be one of {', '.join(repr(n) for n in MODEL_NAMES)}, got {name!r}"
        )
    return name


def create_visual(name: str) -> VisualTower:
    """A randomly initialised visual tower of a published architecture.

    Args:
        name: ``"RN50"``, ``"RN101"``, ``"ViT-B/32"`` or ``"ViT-B/16"``.

    Returns:
        The tower in eval mode with frozen weights (``requires_grad=False``), float32, CPU.
        Call it on ``(B, 3, 224, 224)`` normalised images to get ``(B, D)`` embeddings
        (D = 1024 for RN50, 512 for the others).

    Raises:
        ValueError: unknown name (the message lists the valid ones).

    Example:
        >>> from vecsketch.clip import create_visual
        >>> tower = create_visual("ViT-B/32")
        >>> tower.embed_dim, tower.input_resolution, tower.layer_names[-1]
        (512, 224, 'embedding')
    """
    _check_name(name)
    tower: VisualTower
    if name in RESNET_CONFIGS:
        tower = ModifiedResNet(**RESNET_CONFIGS[name])
    else:
        tower = VisionTransformer(**VIT_CONFIGS[name])
    return tower.eval().requires_grad_(False)


def clip_cache_dir() -> Path:
    """``~/.cache/clip``, where OpenAI's ``clip.load`` stores the published weight files."""
    return Path(os.path.expanduser("~/.cache/clip"))


def _how_to_provide(name: str | None) -> str:
    files = PUBLISHED_FILES[name] if name else ", ".join(PUBLISHED_FILES.values())
    return (
        "Provide CLIP weights by one of: passing path=... to load_visual; setting "
        f"{WEIGHTS_ENV_VAR} to a weights file or to a folder holding {files}; or putting the "
        f"published OpenAI file ({files}) in {clip_cache_dir()}. vecsketch never downloads "
        "weights."
    )


def resolve_weights_path(path: str | os.PathLike | None = None, *, name: str | None = None) -> Path:
    """Find the weights file :func:`load_visual` would read.

    Args:
        path: a weights file, or a folder holding published file names (``RN101.pt``...).
            When given, nothing else is searched.
        name: architecture whose published file to look for in folders (see
            :data:`PUBLISHED_FILES`); ``None`` accepts any of them as long as a folder holds
            exactly one.

    Returns:
        The path of an existing file.

    Raises:
        FileNotFoundError: nothing found; the message lists every place searched and how to
            provide weights.
        ValueError: a folder holds several published files and ``name`` is None, or bad name.

    Example:
        >>> from vecsketch.clip import resolve_weights_path
        >>> resolve_weights_path(name="RN101")  # doctest: +SKIP
        PosixPath('/home/me/.cache/clip/RN101.pt')
    """
    if name is not None:
        _check_name(name)
    if path is not None:
        if not isinstance(path, (str, os.PathLike)):
            raise TypeError(f"path must be a str or os.PathLike, got {type(path).__name__}")
        locations = [(Path(path).expanduser(), "path argument", False)]
    else:
        locations = []
        env = os.environ.get(WEIGHTS_ENV_VAR)
        if env:
            locations.append((Path(env).expanduser(), f"${WEIGHTS_ENV_VAR}", False))
        locations.append((clip_cache_dir(), "CLIP cache folder", True))

    looked: list[str] = []
    wanted = [name] if name else list(MODEL_NAMES)
    for location, why, is_folder in locations:
        if location.is_file():
            return location
        if location.is_dir() or is_folder:
            files = [location / PUBLISHED_FILES[n] for n in wanted]
            found = [f for f in files if f.is_file()]
            if len(found) == 1:
                return found[0]
            if len(found) > 1:
                raise ValueError(
                    f"{location} ({why}) holds several CLIP weight files "
                    f"({', '.join(f.name for f in found)}); pass name=... to choose one"
                )
            looked += [f"{f} ({why}: no such file)" for f in files]
        else:
            looked.append(f"{location} ({why}: does not exist)")
    what = f"for {name}" if name else "(any architecture)"
    raise FileNotFoundError(
        f"no CLIP weights found {what}. Looked in:\n"
        + "".join(f"  - {entry}\n" for entry in looked)
        + _how_to_provide(name)
    )


# What a CLIP weights file should be, for error messages.
_EXPECTED_FILE = (
    "expected a CLIP checkpoint (OpenAI .pt TorchScript archive or a state dict / open_clip "
    "checkpoint)"
)


def _read_weights_file(path: Path) -> Any:
    # The format is decided from the contents (zip layout, pickle), never from the file name.
    obvious = describe_content(path, "checkpoint")  # empty, an HTML page, text
    if obvious is not None:
        raise ValueError(f"cannot read CLIP weights {path}: {obvious}; {_EXPECTED_FILE}")
    if is_torchscript_archive(path):
        return read_torchscript_state_dict(path)
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        # torch's restricted unpickler names the refused global ("Unsupported global: GLOBAL
        # os.system ...", "... unsupported GLOBAL ...", "call reduce for unrecognized function");
        # other unpickling errors mean a corrupted or foreign file.
        text = str(exc)
        if "GLOBAL" in text or "unrecognized function" in text:
            found = re.search(r"GLOBAL ([\w.]+)|unrecognized function (\S+)", text)
            culprit = f" (it asks for {found.group(1) or found.group(2)})" if found else ""
            raise UnsafeCheckpointError(
                f"refusing to load {path}: it holds pickled Python objects other than tensors "
                f"and containers{culprit}. Such a file may try to run code, or it is a whole "
                "model saved with torch.save(model); it was not loaded. Only state dicts are "
                "loaded: re-save it with torch.save(model.state_dict(), path)."
            ) from exc
        raise _unreadable(path, exc) from exc
    except Exception as exc:  # only torch's reader ran: truncated, corrupted or foreign file
        raise _unreadable(path, exc) from exc


def _unreadable(path: Path, exc: BaseException) -> ValueError:
    # torch_error_text drops torch's advice to retry with weights_only=False.
    return ValueError(
        f"cannot read CLIP weights {path}: it is damaged or not a checkpoint "
        f"({torch_error_text(exc)}); {_EXPECTED_FILE}"
    )


def _visual_tensors(obj: Any, source: str) -> dict[str, torch.Tensor]:
    """Reduce any accepted checkpoint layout to the visual tower's own key names."""
    if isinstance(obj, Mapping) and isinstance(obj.get("state_dict"), Mapping):
        obj = obj["state_dict"]  # open_clip training checkpoints
    if not isinstance(obj, Mapping):
        raise ValueError(f"{source} does not hold a state dict (got {type(obj).__name__})")
    sd = {k: v for k, v in obj.items() if isinstance(k, str) and isinstance(v, torch.Tensor)}
    # DistributedDataParallel wraps every key in "module.".
    sd = {(k[len("module.") :] if k.startswith("module.") else k): v for k, v in sd.items()}
    if any(k.startswith("visual.") for k in sd):
        # A whole CLIP model: keep the image tower, drop the text tower and logit_scale.
        sd = {k[len("visual.") :]: v for k, v in sd.items() if k.startswith("visual.")}
    return sd


def _square_grid(n_tokens: int, key: str, source: str) -> int:
    g = math.isqrt(max(n_tokens - 1, 0))
    if g < 1 or g * g + 1 != n_tokens:
        raise ValueError(f"{source}: {key} has {n_tokens} rows, expected 1 + a square number")
    return g


def _block_count(sd: Mapping[str, torch.Tensor], prefix: str, source: str) -> int:
    depth = prefix.count(".")
    parts = {k.split(".")[depth] for k in sd if k.startswith(prefix)}
    indices = {int(p) for p in parts if p.isdigit()}  # other names surface as unexpected keys
    if indices != set(range(len(indices))) or not indices:
        raise ValueError(f"{source}: blocks {prefix}N are not numbered 0..n-1: {sorted(indices)}")
    return len(indices)


def _infer_architecture(
    sd: Mapping[str, torch.Tensor], source: str, activation: str, heads: int | None = None
) -> tuple[type[VisualTower], dict[str, Any]]:
    """Tower class and constructor arguments from key names and shapes (as CLIP's own loader);
    ``heads`` overrides the published head count, which the weights do not store."""

    def head_count(dim: int, published: int) -> int:
        if heads is None:
            return published
        if dim % heads:
            raise ValueError(f"heads={heads} does not divide the attention width {dim} of {source}")
        return heads

    try:
        if "attnpool.positional_embedding" in sd:
            layers = tuple(_block_count(sd, f"layer{i}.", source) for i in range(1, 5))
            width = sd["layer1.0.conv1.weight"].shape[0]
            pos = sd["attnpool.positional_embedding"]
            if pos.shape[1] != 32 * width:
                raise ValueError(
                    f"{source}: attnpool.positional_embedding has width {pos.shape[1]}, "
                    f"expected 32 * {width}"
                )
            grid = _square_grid(pos.shape[0], "attnpool.positional_embedding", source)
            # Heads are not stored in the weights; every CLIP ResNet uses 64-wide heads.
            return ModifiedResNet, dict(
                layers=layers,
                output_dim=sd["attnpool.c_proj.weight"].shape[0],
                heads=head_count(width * 32, width * 32 // 64),
                input_resolution=grid * 32,
                width=width,
            )
        if "proj" in sd and "class_embedding" in sd and "conv1.weight" in sd:
            width, _, patch, _ = sd["conv1.weight"].shape
            grid = _square_grid(sd["positional_embedding"].shape[0], "positional_embedding", source)
            if width % 64 and heads is None:
                raise ValueError(
                    f"{source}: ViT width {width} is not a multiple of 64, so the number of "
                    "attention heads (width // 64 in every CLIP ViT) cannot be inferred; "
                    "give heads="
                )
            return VisionTransformer, dict(
                input_resolution=grid * patch,
                patch_size=patch,
                width=width,
                layers=_block_count(sd, "transformer.resblocks.", source),
                heads=head_count(width, width // 64),
                output_dim=sd["proj"].shape[1],
                activation=activation,
            )
    except KeyError as exc:
        raise ValueError(f"{source}: CLIP visual tower is missing key {exc}") from exc
    sample = ", ".join(sorted(sd)[:8]) or "none"
    raise ValueError(
        f"{source}: not a CLIP visual tower this library knows. Expected ResNet keys "
        "(visual.conv1.weight, visual.layer1.0.conv1.weight, visual.attnpool.positional_embedding"
        ") or ViT keys (visual.conv1.weight, visual.class_embedding, visual.proj, "
        f"visual.transformer.resblocks.0...); found tensor keys: {sample}"
    )


def visual_from_state_dict(
    state_dict: Mapping[str, Any],
    *,
    device: str | torch.device = "cpu",
    dtype: torch.dtype = torch.float32,
    activation: str = "quick_gelu",
    source: str = "state_dict",
    heads: int | None = None,
) -> VisualTower:
    """Build the tower a state dict describes and load it (strictly).

    Args:
        state_dict: any layout :func:`load_visual` accepts (``visual.`` prefix or not,
            ``{"state_dict": ...}`` / ``module.`` wrapping), tensors of any float dtype.
        device: where the tower lives.
        dtype: floating dtype of the tower (fp16 weights are converted).
        activation: ViT MLP activation (``"quick_gelu"`` for OpenAI weights, ``"gelu"`` for
            open_clip models trained without QuickGELU); ignored for ResNets.
        source: how to name the weights in error messages.
        heads: attention heads of the tower's attention (the ResNet's attention pool, the ViT's
            blocks). The weights do not store it; None takes the published rule (64 channels
            per head, as every OpenAI and open_clip tower): give it for a tower trained with
            another count, whose outputs would otherwise differ without any error.

    Returns:
        The tower in eval mode with frozen weights.

    Raises:
        ValueError: not a recognised tower, missing/unexpected keys or wrong shapes.

    Example:
        >>> from vecsketch.clip import create_visual, visual_from_state_dict
        >>> sd = create_visual("RN50").state_dict()
        >>> visual_from_state_dict(sd).name
        'RN50'
    """
    if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
        raise TypeError(f"dtype must be a floating torch.dtype, got {dtype!r}")
    if activation not in ("quick_gelu", "gelu"):
        raise ValueError(f"activation must be 'quick_gelu' or 'gelu', got {activation!r}")
    try:
        device = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise ValueError(f"device must name a torch device, got {device!r}") from exc
    if heads is not None and (isinstance(heads, bool) or not isinstance(heads, int) or heads < 1):
        raise ValueError(f"heads must be a positive int or None, got {heads!r}")
    sd = _visual_tensors(state_dict, source)
    cls, config = _infer_architecture(sd, source, activation, heads)
    # Build on the meta device: no time spent on a random init that is overwritten anyway.
    with torch.device("meta"):
        tower = cls(**config)
    expected = tower.state_dict()
    for key in expected:  # older checkpoints predate BatchNorm's counter buffer
        if key.endswith("num_batches_tracked") and key not in sd:
            sd[key] = torch.zeros((), dtype=torch.long)
    missing = sorted(set(expected) - set(sd))
    unexpected = sorted(set(sd) - set(expected))
    if missing or unexpected:
        raise ValueError(
            f"{source} does not match the inferred {tower.name}: "
            f"missing keys {missing[:10]}{' ...' if len(missing) > 10 else ''}, "
            f"unexpected keys {unexpected[:10]}{' ...' if len(unexpected) > 10 else ''}"
        )
    wrong = [
        f"{k}: {tuple(sd[k].shape)} vs {tuple(v.shape)}"
        for k, v in expected.items()
        if tuple(sd[k].shape) != tuple(v.shape)
    ]
    if wrong:
        raise ValueError(f"{source}: shapes do not match the inferred {tower.name}: {wrong[:10]}")
    tower = tower.to_empty(device=device)
    tower.load_state_dict(sd, strict=True)  # copies and converts fp16 -> float32
    return tower.to(dtype=dtype).eval().requires_grad_(False)


def load_visual_state_dict(path: str | os.PathLike) -> dict[str, torch.Tensor]:
    """Read a weights file and return the visual tower's tensors under their own key names.

    Args:
        path: TorchScript archive or ``torch.save``-d state dict (any layout of
            :func:`load_visual`).

    Returns:
        ``{"conv1.weight": tensor, ...}`` on the CPU in the stored dtype (no ``visual.`` or
        ``module.`` prefix; text-tower keys dropped).

    Example:
        >>> from vecsketch.clip import load_visual_state_dict
        >>> sd = load_visual_state_dict("~/.cache/clip/ViT-B-32.pt")  # doctest: +SKIP
        >>> sd["proj"].shape  # doctest: +SKIP
        torch.Size([768, 512])
    """
    path = Path(path).expanduser()
    if not path.is_file():
        raise FileNotFoundError(f"CLIP weights file not found: {path}. {_how_to_provide(None)}")
    return _visual_tensors(_read_weights_file(path), str(path))


def load_visual(
    path: str | os.PathLike | None = None,
    *,
    name: str | None = None,
    device: str | torch.device = "cpu",
    dtype: torch.dtype = torch.float32,
    activation: str = "quick_gelu",
    heads: int | None = None,
) -> VisualTower:
    """Load a CLIP visual tower from a weights file, inferring its architecture.

    Args:
        path: weights file (or folder of published file names). ``None``: use
            ``$VECSKETCH_CLIP_WEIGHTS``, then ``~/.cache/clip`` (see
            :func:`resolve_weights_path`).
        name: expected architecture (``"RN101"``...): selects the published file name in
            folders and is checked against the architecture found in the file.
        device: where the tower lives.
        dtype: floating dtype of the tower; fp16 archives are converted (default float32).
        activation: ViT MLP activation, see :func:`visual_from_state_dict`.
        heads: attention heads, for towers trained with another count than the published
            64 channels per head (see :func:`visual_from_state_dict`).

    Returns:
        The tower (:class:`ModifiedResNet` or :class:`VisionTransformer`) in eval mode with
        frozen weights. ``tower(normalize(images))`` maps ``(B, 3, 224, 224)`` to ``(B, D)``.

    Raises:
        FileNotFoundError: no weights found (lists every place searched).
        UnsafeCheckpointError: the file would need to run code to load.
        ValueError: unrecognised or inconsistent weights, or ``name`` does not match.

    Example:
        >>> from vecsketch.clip import load_visual, normalize
        >>> tower = load_visual(name="RN101")  # doctest: +SKIP
        >>> tower(normalize(images)).shape  # images: (B, 3, 224, 224) in [0, 1]  # doctest: +SKIP
        torch.Size([B, 512])
    """
    file = resolve_weights_path(path, name=name)
    tower = visual_from_state_dict(
        load_visual_state_dict(file),
        device=device,
        dtype=dtype,
        activation=activation,
        source=str(file),
        heads=heads,
    )
    if name is not None and tower.name != name:
        raise ValueError(f"{file} holds a {tower.name} tower, but name={name!r} was requested")
    return tower
