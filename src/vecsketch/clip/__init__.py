"""CLIP's visual towers (RN50, RN101, ViT-B/32, ViT-B/16), implemented in plain PyTorch.

Structure and state-dict key names match OpenAI's published models, so their weights load
(see :func:`load_visual`); the loader never runs code from a weights file. Feed towers
:func:`normalize`-d RGB images; ``tower(images)`` is CLIP's image embedding and
``tower.forward_features(images, ["layer3"])`` gives intermediate features, stopping after the
deepest layer requested. See ``docs/clip.md``.
"""

from .archive import UnsafeCheckpointError, is_torchscript_archive, read_torchscript_state_dict
from .loading import (
    MODEL_NAMES,
    PUBLISHED_FILES,
    WEIGHTS_ENV_VAR,
    clip_cache_dir,
    create_visual,
    load_visual,
    load_visual_state_dict,
    resolve_weights_path,
    visual_from_state_dict,
)
from .preprocess import CLIP_MEAN, CLIP_STD, normalize
from .resnet import ModifiedResNet
from .tower import VisualTower
from .vit import VisionTransformer

__all__ = [
    "CLIP_MEAN",
    "CLIP_STD",
    "MODEL_NAMES",
    "PUBLISHED_FILES",
    "WEIGHTS_ENV_VAR",
    "ModifiedResNet",
    "UnsafeCheckpointError",
    "VisionTransformer",
    "VisualTower",
    "clip_cache_dir",
    "create_visual",
    "is_torchscript_archive",
    "load_visual",
    "load_visual_state_dict",
    "normalize",
    "read_torchscript_state_dict",
    "resolve_weights_path",
    "visual_from_state_dict",
]
