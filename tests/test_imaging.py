"""vecsketch.imaging: one pixel grid, one luma/ink, one Gaussian blur for the whole package.

Checked against hand-computed values (Rec. 709 weights, pixel centres), scipy's Gaussian filter,
and the source (no other module defines these helpers again).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest
import torch

import vecsketch
from vecsketch import imaging
from vecsketch.imaging import gaussian_blur, ink, luma, pixel_centres

# Rec. 709 (skimage's rounding): red, green, blue.
WR, WG, WB = 0.2125, 0.7154, 0.0721


def _colour_patches(dtype=torch.float64) -> torch.Tensor:
    """(1, 3, 2, 3): red, green, blue / yellow, grey 0.5, white."""
    rgb = [[(1, 0, 0), (0, 1, 0), (0, 0, 1)], [(1, 1, 0), (0.5, 0.5, 0.5), (1, 1, 1)]]
    return torch.tensor(rgb, dtype=dtype).permute(2, 0, 1)[None]


# --------------------------------------------------------------------------- pixel grid
def test_pixel_centres_are_pixel_centres():
    c = pixel_centres(3, 4, dtype=torch.float64)
    assert c.shape == (3, 4, 2) and c.dtype == torch.float64
    for i in range(3):
        for j in range(4):
            assert c[i, j].tolist() == [j + 0.5, i + 0.5]


def test_pixel_centres_fall_in_their_own_pixel():
    from vecsketch.metrics.region import nearest_pixel

    c = pixel_centres(5, 7)
    idx, inside = nearest_pixel(c, 5, 7)
    assert bool(inside.all())
    assert idx.flatten().tolist() == list(range(35))  # pixel (i, j) is flat index i * W + j


@pytest.mark.parametrize("bad", [-1, 2.5, True, "3"])
def test_pixel_centres_rejects_bad_sizes(bad):
    with pytest.raises(ValueError, match="height"):
        pixel_centres(bad, 4)


# --------------------------------------------------------------------------- luma and ink
def test_luma_is_rec709_by_hand():
    y = luma(_colour_patches())[0, 0]
    expected = [[WR, WG, WB], [WR + WG, 0.5, 1.0]]
    assert torch.allclose(y, torch.tensor(expected, dtype=torch.float64), atol=1e-12)
    grey = torch.rand(2, 1, 3, 3)
    assert luma(grey) is grey


def test_losses_ink_map_and_metrics_ink_agree_on_a_coloured_image():
    from vecsketch.losses import ink_map
    from vecsketch.metrics import ink as metrics_ink

    x = _colour_patches()
    a, b = ink_map(x), metrics_ink(x)
    assert torch.allclose(a, b, atol=0, rtol=0)
    expected = 1.0 - torch.tensor([[WR, WG, WB], [WR + WG, 0.5, 1.0]], dtype=torch.float64)
    assert torch.allclose(a[0, 0], expected, atol=1e-12)


def test_ink_of_white_paper_is_exactly_zero_and_keeps_its_gradient():
    """A clamp would cut d ink / d image at paper pixels, which the losses need."""
    x = torch.ones(1, 3, 4, 4, requires_grad=True)
    y = ink(x)
    assert bool((y == 0).all())
    y.sum().backward()
    g = x.grad[0, :, 0, 0]
    assert torch.allclose(g, -torch.tensor([WR, WG, WB]))


def test_ink_rejects_non_images():
    with pytest.raises(ValueError, match="images"):
        ink(torch.rand(1, 2, 3, 3))
    with pytest.raises(TypeError, match="images"):
        ink(torch.ones(1, 3, 2, 2, dtype=torch.uint8))


def test_flow_grey_frames_use_the_same_luma():
    from vecsketch.flow import _to_gray_u8

    g = _to_gray_u8(_colour_patches())[0]
    # floor(255 w + 0.5): 54.19 -> 54, 182.43 -> 182, 18.39 -> 18, 236.6 -> 237, 128, 255
    assert g.tolist() == [[54, 182, 18], [237, 128, 255]]


def test_atlas_registration_grey_uses_the_same_luma():
    from vecsketch.atlas.init import _gray

    g = _gray(_colour_patches(torch.float32)[0])
    assert g.dtype.name == "float32"
    assert torch.allclose(torch.from_numpy(g), luma(_colour_patches(torch.float32))[0, 0])


# --------------------------------------------------------------------------- Gaussian blur
@pytest.mark.parametrize("sigma, truncate", [(1.7, 4.0), (0.8, 4.0), (1.0, 3.0), (2.3, 2.5)])
def test_gaussian_blur_matches_scipy(sigma, truncate):
    ndimage = pytest.importorskip("scipy.ndimage")
    g = torch.Generator().manual_seed(3)
    x = torch.rand(2, 3, 17, 23, dtype=torch.float64, generator=g)
    ref = ndimage.gaussian_filter(
        x.numpy(), (0, 0, sigma, sigma), mode="nearest", truncate=truncate
    )
    out = gaussian_blur(x, sigma, truncate=truncate)
    assert torch.allclose(out, torch.from_numpy(ref), atol=1e-12)


def test_gaussian_blur_of_zero_width_is_the_identity_and_constants_stay():
    x = torch.rand(1, 2, 5, 6)
    assert gaussian_blur(x, 0.0) is x
    c = torch.full((1, 1, 6, 5), 0.3, dtype=torch.float64)
    assert torch.allclose(gaussian_blur(c, 2.0), c, atol=1e-15)


@pytest.mark.parametrize("kwargs, word", [({"sigma": -1.0}, "sigma"), ({"sigma": float("nan")}, "sigma"),
                                          ({"sigma": 1.0, "truncate": 0.0}, "truncate")])  # fmt: skip
def test_gaussian_blur_rejects_bad_widths(kwargs, word):
    with pytest.raises(ValueError, match=word):
        gaussian_blur(torch.rand(1, 1, 4, 4), **kwargs)


# --------------------------------------------------------------------------- one owner
def test_gradient_magnitude_by_hand_and_rejects_non_grey_images():
    step = torch.zeros(1, 1, 3, 4, dtype=torch.float64)
    step[..., 2:] = 1.0  # a 0 -> 1 step between columns 1 and 2: 0.5 on both sides
    g = imaging.gradient_magnitude(step, eps=0.0)
    assert torch.equal(g[0, 0], torch.tensor([[0.0, 0.5, 0.5, 0.0]] * 3, dtype=torch.float64))
    for bad, word in [(torch.rand(1, 3, 4, 4), "shape"), (torch.rand(2, 5, 5), "shape"),
                      (torch.ones(1, 1, 4, 4, dtype=torch.int64), "float"), ([[0.0]], "Tensor")]:  # fmt: skip
        with pytest.raises((TypeError, ValueError), match=word):
            imaging.gradient_magnitude(bad)


def test_old_names_are_the_one_implementation():
    from vecsketch.losses import ink_map
    from vecsketch.metrics import ink as metrics_ink
    from vecsketch.metrics import motion, region

    assert motion.pixel_centres is imaging.pixel_centres
    assert region.nearest_pixel is imaging.nearest_pixel
    assert region.gaussian_blur is imaging.gaussian_blur
    assert ink_map is metrics_ink is region.ink is imaging.ink


@pytest.mark.parametrize(
    "old, new",
    [("gaussian_blur", "gaussian_blur"), ("gaussian_kernel1d", "gaussian_kernel1d"),
     ("gradient_magnitude", "gradient_magnitude"), ("luminance", "luma")],
)  # fmt: skip
def test_the_old_filters_module_warns_and_names_the_new_home(old, new):
    from vecsketch.losses import filters

    with pytest.warns(DeprecationWarning, match=rf"vecsketch\.imaging\.{new}\b"):
        got = getattr(filters, old)
    assert got is getattr(imaging, new)
    with pytest.raises(AttributeError, match="no_such_filter"):
        filters.no_such_filter  # noqa: B018


CONCEPTS = {
    "pixel_centres", "_pixel_centres", "gaussian_kernel1d", "gaussian_blur", "luma", "luminance",
    "ink", "ink_map", "gradient_magnitude", "nearest_pixel",
}  # fmt: skip


def test_no_other_module_defines_these_helpers_again():
    root = Path(vecsketch.__file__).resolve().parent
    found = []
    for path in sorted(root.rglob("*.py")):
        if path.name == "imaging.py" and path.parent == root:
            continue
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and node.name in CONCEPTS:
                found.append(f"{path.relative_to(root)}:{node.lineno} {node.name}")
    assert not found, "copies of vecsketch.imaging helpers: " + ", ".join(found)
