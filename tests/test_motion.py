"""vecsketch.motion: the one home of Motion, and Motion.to.

The truth for ``.to`` is the tensors themselves: values compared against the original fields
(an upcast float32 is exact in float64), dtypes and devices read off the results, identity (``is``)
for the no-copy rule that mirrors ``torch.Tensor.to``. The meta device gives a real device move on
a CPU-only machine.
"""

from __future__ import annotations

import pytest
import torch

import vecsketch.metrics
import vecsketch.metrics.motion
import vecsketch.motion
from vecsketch.data import synthetic_clip
from vecsketch.motion import Motion, motion_from_affine, motion_from_callable

FIELDS = ("backward", "forward")
FLAGS = ("backward_valid", "forward_valid")


@pytest.fixture(scope="module")
def motion() -> Motion:
    return motion_from_affine(synthetic_clip(frames=4, size=16))


def test_old_paths_are_the_one_implementation():
    for name in vecsketch.motion.__all__:
        new = getattr(vecsketch.motion, name)
        assert getattr(vecsketch.metrics.motion, name) is new, name
        if name in vecsketch.metrics.__all__:
            assert getattr(vecsketch.metrics, name) is new, name
    # The metrics keep exporting every builder they exported before the move.
    for name in ("Motion", "affine_point_map", "as_motion", "default_motion",
                 "motion_from_affine", "motion_from_callable", "motion_from_flow", "warp"):  # fmt: skip
        assert name in vecsketch.metrics.__all__, name


def test_to_dtype_casts_the_fields_and_keeps_the_masks_bool(motion):
    assert motion.forward.dtype == torch.float32 and motion.masks is not None
    m64 = motion.to(dtype=torch.float64)
    assert isinstance(m64, Motion) and m64 is not motion
    for name in FIELDS:
        got, was = getattr(m64, name), getattr(motion, name)
        assert got.dtype == torch.float64 and got.shape == was.shape
        assert torch.equal(got, was.double())  # float32 -> float64 is exact
    for name in (*FLAGS, "masks"):
        got, was = getattr(m64, name), getattr(motion, name)
        assert got.dtype == torch.bool and torch.equal(got, was)
    assert m64.source == motion.source and m64.point_map is motion.point_map
    # The moved motion still maps points like the original (the exact point map is kept).
    xy = torch.tensor([[5.25, 7.5], [10.0, 3.0]], dtype=torch.float64)
    a, ka = m64.map_points(1, xy)
    b, kb = motion.map_points(1, xy)
    assert a.dtype == torch.float64 and torch.equal(a, b) and torch.equal(ka, kb)


def test_to_the_same_place_copies_nothing(motion):
    same = motion.to("cpu")
    for name in (*FIELDS, *FLAGS, "masks"):
        assert getattr(same, name) is getattr(motion, name), name
    none = motion.to()
    assert none.forward is motion.forward and none.backward_valid is motion.backward_valid
    also = motion.to(torch.device("cpu"), torch.float32)
    assert also.backward is motion.backward


def test_to_another_device_moves_every_tensor(motion):
    moved = motion.to("meta", torch.float64)
    for name in (*FIELDS, *FLAGS, "masks"):
        t = getattr(moved, name)
        assert t.device.type == "meta" and t.shape == getattr(motion, name).shape, name
    assert moved.forward.dtype == torch.float64 and moved.forward_valid.dtype == torch.bool
    assert motion.forward.device.type == "cpu"  # the original stays where it was


def test_to_keeps_missing_masks_missing():
    still = motion_from_callable(lambda src, dst, xy: xy.clone(), 3, 8, 8)
    assert still.masks is None
    m = still.to(dtype=torch.float64)
    assert m.masks is None and m.forward.dtype == torch.float64
    assert torch.equal(m.forward, torch.zeros(2, 2, 8, 8, dtype=torch.float64))


@pytest.mark.parametrize("bad", [torch.int64, torch.bool, "float64", 64])
def test_to_rejects_a_dtype_that_is_not_floating(motion, bad):
    with pytest.raises(TypeError, match="dtype"):
        motion.to(dtype=bad)


def test_to_rejects_a_device_that_is_not_one(motion):
    with pytest.raises(TypeError, match="device"):
        motion.to(device=1.5)
