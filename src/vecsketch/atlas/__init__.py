"""Layered Neural Atlases (Kasten et al. 2021): video points -> consistent atlas coordinates.

Train with :func:`fit_atlas`, then ask :meth:`LayeredAtlas.map_foreground` where a pixel of a
frame lies in the foreground atlas. Coordinates: :mod:`vecsketch.atlas.coords`; maths and
presets: ``docs/atlas.md``.
"""

import importlib as _importlib
import warnings as _warnings
from typing import Any as _Any

from vecsketch.atlas.alpha import AlphaNetwork
from vecsketch.atlas.color import AtlasColor
from vecsketch.atlas.config import AtlasConfig
from vecsketch.atlas.encoding import GridEncoding, PositionalEncoding
from vecsketch.atlas.export import atlas_contour_maps, atlas_coverage, atlas_texture, export_atlas
from vecsketch.atlas.mapping import AtlasMapping
from vecsketch.atlas.metrics import (
    DEFAULT_PAIRS,
    CorrespondenceResult,
    PairError,
    correspondence_error,
    mask_iou,
    psnr,
)
from vecsketch.atlas.model import LayeredAtlas
from vecsketch.atlas.train import fit_atlas

__all__ = [
    "DEFAULT_PAIRS",
    "AlphaNetwork",
    "AtlasColor",
    "AtlasConfig",
    "AtlasMapping",
    "CorrespondenceResult",
    "GridEncoding",
    "LayeredAtlas",
    "PairError",
    "PositionalEncoding",
    "atlas_contour_maps",
    "atlas_coverage",
    "atlas_texture",
    "correspondence_error",
    "export_atlas",
    "fit_atlas",
    "mask_iou",
    "psnr",
]


def __getattr__(name: str) -> _Any:
    # vecsketch.atlas.colour was renamed vecsketch.atlas.color (US spelling); the old module
    # stays importable as a deprecated alias.
    if name == "colour":
        _warnings.warn(
            "vecsketch.atlas.colour is deprecated; use vecsketch.atlas.color",
            DeprecationWarning,
            stacklevel=2,
        )
        return _importlib.import_module("vecsketch.atlas.colour")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
