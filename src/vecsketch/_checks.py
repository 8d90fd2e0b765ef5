"""Argument checking shared by the public functions.

Every public entry point validates its inputs up front so that bad input fails with a message
naming the argument, what it got and what was expected, instead of a NaN or a traceback from deep
inside torch.
"""

from __future__ import annotations

import math
import numbers
import os
from collections.abc import Sequence
from typing import Literal, overload

import numpy as np
import torch

_FLOAT_DTYPES = (torch.float32, torch.float64)


def describe(x: object) -> str:
    """Short description of a value for error messages: shape and dtype for tensors."""
    if isinstance(x, torch.Tensor):
        return f"tensor of shape {tuple(x.shape)} and dtype {x.dtype}"
    return (
        f"{type(x).__name__} {x!r}" if not isinstance(x, (list, tuple)) else f"{type(x).__name__}"
    )


def require_tensor(name: str, x: object) -> torch.Tensor:
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {describe(x)}")
    return x


def require_float(name: str, x: torch.Tensor) -> torch.Tensor:
    """Require float32 or float64 (half precision is not supported: distances lose pixels)."""
    if x.dtype not in _FLOAT_DTYPES:
        raise TypeError(
            f"{name} must be float32 or float64, got dtype {x.dtype}"
            + (" (half precision is not supported)" if x.is_floating_point() else "")
        )
    return x


def require_finite(name: str, x: torch.Tensor) -> torch.Tensor:
    if not bool(torch.isfinite(x).all()):
        bad = (~torch.isfinite(x)).nonzero()[0].tolist()
        raise ValueError(f"{name} must be finite, found NaN or inf at index {tuple(bad)}")
    return x


def require_shape(name: str, x: torch.Tensor, expected: Sequence[int | None], text: str) -> None:
    """Check ``x.shape`` against ``expected`` (None = any size); ``text`` describes it."""
    ok = x.dim() == len(expected) and all(
        e is None or e == s for e, s in zip(expected, x.shape, strict=True)
    )
    if not ok:
        raise ValueError(f"{name} must have shape {text}, got {tuple(x.shape)}")


def require_range(name: str, x: torch.Tensor, lo: float, hi: float) -> None:
    if x.numel() and (bool((x < lo).any()) or bool((x > hi).any())):
        raise ValueError(
            f"{name} must lie in [{lo}, {hi}], got values in "
            f"[{float(x.min()):.6g}, {float(x.max()):.6g}]"
        )


def require_positive_int(name: str, value: object, minimum: int = 1) -> int:
    if isinstance(value, np.integer):
        value = int(value)
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"{name} must be an int, got {describe(value)}")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    return value


def _bound(v: float) -> str:
    """A bound as people write it: ``2**63`` rather than 9223372036854775808."""
    if isinstance(v, int) and v >= 2**32 and v & (v - 1) == 0:
        return f"2**{v.bit_length() - 1}"
    return repr(v)


def _number_text(
    minimum: float | None,
    maximum: float | None,
    exclusive_min: bool,
    exclusive_max: bool,
    integer: bool,
    allow_none: bool,
) -> str:
    """What :func:`require_number` expects, in words: 'a number >= 0', 'an int in [0, 2**63)'."""
    noun = "int" if integer else "number"
    positive = minimum == 0 and exclusive_min or integer and minimum == 1 and not exclusive_min
    if positive and maximum is None:
        text = f"a positive {noun}"
    elif minimum is not None and maximum is not None:
        lo, hi = "(" if exclusive_min else "[", ")" if exclusive_max else "]"
        text = f"{'an' if integer else 'a'} {noun} in {lo}{_bound(minimum)}, {_bound(maximum)}{hi}"
    elif minimum is not None:
        text = (
            f"{'an' if integer else 'a'} {noun} {'>' if exclusive_min else '>='} {_bound(minimum)}"
        )
    elif maximum is not None:
        text = (
            f"{'an' if integer else 'a'} {noun} {'<' if exclusive_max else '<='} {_bound(maximum)}"
        )
    else:
        text = "an int" if integer else "a finite number"
    return text + (" or None" if allow_none else "")


# What the call returns, for the type checker: an int with integer=True, None only when
# allow_none lets it through (an int is a float to a type checker).
@overload
def require_number(
    name: str,
    value: object,
    *,
    minimum: float | None = ...,
    maximum: float | None = ...,
    exclusive_min: bool = ...,
    exclusive_max: bool = ...,
    allow_none: Literal[False] = ...,
    integer: Literal[True],
) -> int: ...
@overload
def require_number(
    name: str,
    value: object,
    *,
    minimum: float | None = ...,
    maximum: float | None = ...,
    exclusive_min: bool = ...,
    exclusive_max: bool = ...,
    allow_none: Literal[False] = ...,
    integer: Literal[False] = ...,
) -> float: ...
@overload
def require_number(
    name: str,
    value: object,
    *,
    minimum: float | None = ...,
    maximum: float | None = ...,
    exclusive_min: bool = ...,
    exclusive_max: bool = ...,
    allow_none: bool,
    integer: Literal[True],
) -> int | None: ...
@overload
def require_number(
    name: str,
    value: object,
    *,
    minimum: float | None = ...,
    maximum: float | None = ...,
    exclusive_min: bool = ...,
    exclusive_max: bool = ...,
    allow_none: bool,
    integer: Literal[False] = ...,
) -> float | None: ...
@overload
def require_number(
    name: str,
    value: object,
    *,
    minimum: float | None = ...,
    maximum: float | None = ...,
    exclusive_min: bool = ...,
    exclusive_max: bool = ...,
    allow_none: bool = ...,
    integer: bool = ...,
) -> float | int | None: ...
def require_number(
    name: str,
    value: object,
    *,
    minimum: float | None = None,
    maximum: float | None = None,
    exclusive_min: bool = False,
    exclusive_max: bool = False,
    allow_none: bool = False,
    integer: bool = False,
) -> float | int | None:
    """The one check of a plain number argument (a setting, a weight, a budget).

    Accepts Python and NumPy ints and floats (returned as Python ``int`` / ``float``, so that a
    config holding them stays JSON-serialisable); with ``integer=True`` only ints. Refuses bool
    (``True`` is not the number 1 here: it is almost always a misplaced flag), NaN, +-inf,
    strings, tensors and None (unless ``allow_none``). Bounds are inclusive unless
    ``exclusive_min`` / ``exclusive_max``.

    Raises:
        TypeError: not a number (or not an int with ``integer=True``), e.g.
            ``seed must be an int in [0, 2**63), got float 1.5``.
        ValueError: NaN, infinite or outside the bounds, e.g.
            ``width must be a positive number, got 0.0``.
    """
    if value is None and allow_none:
        return None
    want = _number_text(minimum, maximum, exclusive_min, exclusive_max, integer, allow_none)
    kinds = numbers.Integral if integer else numbers.Real
    # Python's bool is an Integral; NumPy's is not a number at all: refuse both explicitly.
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, kinds):
        raise TypeError(f"{name} must be {want}, got {describe(value)}")
    v: float | int = int(value) if isinstance(value, numbers.Integral) else float(value)
    if isinstance(v, float) and not math.isfinite(v):
        raise ValueError(f"{name} must be {want}, got {value!r}")
    low = minimum is not None and (v <= minimum if exclusive_min else v < minimum)
    high = maximum is not None and (v >= maximum if exclusive_max else v > maximum)
    if low or high:
        raise ValueError(f"{name} must be {want}, got {value!r}")
    return v


def require_bool(name: str, value: object) -> bool:
    """``True`` or ``False`` (NumPy's bool too); refuses ``"no"``, ``0``, ``2``, None ...

    A string such as ``"no"`` is truthy, so taking ``bool(value)`` would silently turn the
    user's "no" into yes.
    """
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    raise TypeError(f"{name} must be True or False, got {describe(value)}")


def _one_of(choices: Sequence[object]) -> str:
    texts = [repr(c) for c in choices]
    return texts[0] if len(texts) == 1 else ", ".join(texts[:-1]) + " or " + texts[-1]


def require_choice(name: str, value: object, choices: Sequence[str]) -> str:
    """One of ``choices`` (strings): ``width_method must be 'paper' or 'reference', got 'x'``."""
    if not isinstance(value, str) or value not in choices:
        if isinstance(value, str):
            raise ValueError(f"{name} must be {_one_of(choices)}, got {value!r}")
        raise TypeError(f"{name} must be {_one_of(choices)}, got {describe(value)}")
    return value


def require_device(name: str, value: object) -> str:
    """A torch device string that exists on this machine: ``"cpu"``, ``"cuda"`` or
    ``"cuda:N"`` (with CUDA and more than N devices), ``"mps"`` (where available).

    A ``torch.device`` is accepted and returned as its string. The wording follows the command
    line's ``--device`` check, so that a config and the CLI refuse a device alike.
    """
    if isinstance(value, torch.device):
        value = str(value)
    expected = "'cpu' or 'cuda' (or 'cuda:N')"
    if not isinstance(value, str):
        raise TypeError(f"{name} must be a torch device string, {expected}, got {describe(value)}")
    try:
        device = torch.device(value)
    except (RuntimeError, TypeError, ValueError):
        raise ValueError(
            f"{name} must be a torch device string like {expected}, got {value!r}"
        ) from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(
                f"{name} {value!r}: CUDA is not available here (torch {torch.__version__}); "
                f"use {name}='cpu'"
            )
        count = torch.cuda.device_count()
        if (device.index or 0) >= count:
            raise ValueError(
                f"{name} {value!r}: this machine has {count} CUDA device(s), numbered from 0"
            )
    elif device.type == "mps":
        mps = getattr(torch.backends, "mps", None)
        if mps is None or not mps.is_available():
            raise ValueError(f"{name} {value!r}: MPS is not available here; use {name}='cpu'")
    elif device.type != "cpu":
        raise ValueError(f"{name} must be a torch device string like {expected}, got {value!r}")
    return value


def require_path_or_none(name: str, value: object) -> str | None:
    """None, or a file path (str or ``os.PathLike``) returned as a str."""
    if value is None or isinstance(value, str):
        return value
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    raise TypeError(f"{name} must be a file path (str) or None, got {describe(value)}")


def same_device(name: str, x: torch.Tensor, ref_name: str, ref: torch.Tensor) -> None:
    if x.device != ref.device:
        raise ValueError(
            f"{name} is on {x.device} but {ref_name} is on {ref.device}; "
            "move them to the same device (vecsketch never moves tensors behind your back)"
        )
