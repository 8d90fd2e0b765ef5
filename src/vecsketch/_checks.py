"""Argument checking shared by the public functions.

Every public entry point validates its inputs up front so that bad input fails with a message
naming the argument, what it got and what was expected, instead of a NaN or a traceback from deep
inside torch.
"""

from __future__ import annotations

from collections.abc import Sequence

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
    if isinstance(value, bool) or not isinstance(value, int):
        try:
            import numpy as np

            if isinstance(value, np.integer):
                value = int(value)
        except ImportError:  # pragma: no cover
            pass
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"{name} must be an int, got {describe(value)}")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    return value


def same_device(name: str, x: torch.Tensor, ref_name: str, ref: torch.Tensor) -> None:
    if x.device != ref.device:
        raise ValueError(
            f"{name} is on {x.device} but {ref_name} is on {ref.device}; "
            "move them to the same device (vecsketch never moves tensors behind your back)"
        )
