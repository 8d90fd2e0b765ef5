"""Layered Neural Atlases (Kasten et al. 2021): video points -> consistent atlas coordinates.

Train with :func:`fit_atlas`, then ask :meth:`LayeredAtlas.map_foreground` where a pixel of a
frame lies in the foreground atlas. Coordinates: :mod:`vecsketch.atlas.coords`; maths and
presets: ``docs/atlas.md``.
"""

from vecsketch.atlas.alpha import AlphaNetwork
from vecsketch.atlas.colour import AtlasColor
from vecsketch.atlas.config import AtlasConfig
from vecsketch.atlas.encoding import GridEncoding, PositionalEncoding
from vecsketch.atlas.export import atlas_coverage, atlas_texture, export_atlas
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
    "atlas_coverage",
    "atlas_texture",
    "correspondence_error",
    "export_atlas",
    "fit_atlas",
    "mask_iou",
    "psnr",
]
