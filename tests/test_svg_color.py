"""One owner per concept: the CSS colour parser and the SVG number spelling."""

import importlib
import re

import pytest
import torch

from vecsketch import color as css
from vecsketch import export, load_svg
from vecsketch import svg as svg_module
from vecsketch.color import parse_css_color
from vecsketch.export import color as export_color
from vecsketch.export import svg_attrs


def test_one_table_one_parser_one_number_format():
    assert export.NAMED_COLORS is export_color.NAMED_COLORS is css.NAMED_COLORS
    assert not hasattr(svg_module, "_NAMED") and not hasattr(svg_module, "_parse_color")
    animated = importlib.import_module("vecsketch.export.animated_svg")  # the name is a function
    assert svg_attrs.fmt is svg_module.format_number is animated.fmt
    assert svg_attrs.rgb is svg_module.rgb_percent and svg_attrs.path_data is svg_module.path_data
    assert svg_attrs.digits_for is svg_module.digits_for
    assert not hasattr(svg_module, "_fmt")


@pytest.mark.parametrize(
    "text, expected",
    [
        ("teal", (0.0, 128 / 255, 128 / 255)),  # CSS names beyond the basic 14
        (" Navy ", (0.0, 0.0, 128 / 255)),
        ("grey", (128 / 255,) * 3),
        ("transparent", (0.0, 0.0, 0.0, 0.0)),
        ("#0f8", (0.0, 1.0, 136 / 255)),
        ("#0f08", (0.0, 1.0, 0.0, 136 / 255)),
        ("#FF000080", (1.0, 0.0, 0.0, 128 / 255)),
        ("rgb(255, 0, 51)", (1.0, 0.0, 0.2)),
        ("RGB(10%, 20.5%, 30%)", (0.1, 0.205, 0.3)),
        ("rgba(0, 0, 255, 0.25)", (0.0, 0.0, 1.0, 0.25)),
        ("rgb(255 0 0 / 50%)", (1.0, 0.0, 0.0, 0.5)),
        ("rgb(300, -5, 0)", (1.0, 0.0, 0.0)),  # CSS clamps
    ],
)
def test_parse_css_color(text, expected):
    assert parse_css_color(text) == pytest.approx(expected, abs=1e-15)


@pytest.mark.parametrize(
    "text", ["nocolour", "#12345", "rgb(1, 2)", "rgb(nan, 0, 0)", "hsl(0,0%,0%)", ""]
)
def test_parse_css_color_errors_name_the_value(text):
    with pytest.raises(
        ValueError, match=r"stroke must be a CSS colour .*got " + re.escape(repr(text))
    ):
        parse_css_color(text, name="stroke")


def test_svg_and_applications_read_a_colour_the_same(tmp_path):
    f = tmp_path / "c.svg"
    f.write_text(
        '<svg xmlns="http://www.w3.org/2000/svg" width="8" height="8">'
        '<path d="M 1 1 L 5 5" stroke="rebeccapurple"/><path d="M 1 1 L 5 5" stroke="#0f08"/></svg>'
    )
    r = load_svg(f, dtype=torch.float64)
    app = export_color.parse_color("c", "rebeccapurple", 1, dtype=torch.float64, device="cpu")
    assert torch.equal(r.colors[0, :3], app[0])
    app = export_color.parse_color("c", "#0f08", 1, dtype=torch.float64, device="cpu")
    assert torch.equal(r.colors[1], app[0])  # the alpha of #rgba is the stroke's opacity
    with pytest.raises(ValueError, match="color must be '#rgb'"):
        export_color.parse_color("color", "nocolour", 1, dtype=torch.float64, device="cpu")
