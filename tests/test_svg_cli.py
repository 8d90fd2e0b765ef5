"""``vecsketch render FILE.svg --png OUT``: what load_svg accepts renders; the PNG is atomic."""

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from vecsketch.cli import main

EDITED = (
    '<svg xmlns="http://www.w3.org/2000/svg" width="16mm" height="12mm" viewBox="0 0 16 12">'
    '<g transform="translate(1,1) rotate(10)" style="stroke:#ff0000;stroke-width:0.5">'
    '<path d="m 2,2 q 4,6 8,0 t 4,0 a 2 2 0 0 1 -4 4 z" fill="none"/></g></svg>'
)


def test_render_reads_an_edited_file(tmp_path: Path, capsys) -> None:
    svg = tmp_path / "edited.svg"
    svg.write_text(EDITED)
    out = tmp_path / "png" / "edited.png"
    assert main(["render", str(svg), "--png", str(out)]) == 0
    img = np.asarray(Image.open(out).convert("RGB"))
    assert img.shape == (45, 60, 3)  # 12 mm x 16 mm at 96 px per inch, rounded
    red = (img[..., 0] > 200) & (img[..., 1] < 120)
    assert red.sum() > 50  # the strokes are drawn in red on white
    assert "wrote" in capsys.readouterr().out
    assert sorted(p.name for p in out.parent.iterdir()) == ["edited.png"]  # no temporary left


@pytest.mark.parametrize(
    "body, words",
    [
        ('<path d="M 8 40 X 20 4 foo" stroke="black"/>', "unexpected 'X'"),
        ('<path d="M 0 0 L 1 1" stroke="black" stroke-width="thick"/>', "'thick'"),
        ('<path d="M 0 0 L 1 1" stroke="black" opacity="nan"/>', "opacity"),
        ('<path d="M 0 0 L 1e39 1" stroke="black"/>', "float32"),
    ],
)
def test_render_reports_bad_svg_in_one_line(tmp_path: Path, capsys, body, words) -> None:
    svg = tmp_path / "bad.svg"
    svg.write_text(f'<svg xmlns="http://www.w3.org/2000/svg" width="64" height="48">{body}</svg>')
    out = tmp_path / "bad.png"
    assert main(["render", str(svg), "--png", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("vecsketch render: error:")
    assert str(svg) in err[0] and words in err[0]
    assert not out.exists()


def test_render_writes_the_png_atomically(tmp_path: Path, monkeypatch, capsys) -> None:
    """A write that dies half-way leaves the previous PNG as it was and no partial file."""
    svg = tmp_path / "edited.svg"
    svg.write_text(EDITED)
    out = tmp_path / "out.png"
    out.write_bytes(b"previous")
    real_save = Image.Image.save

    def dies_half_way(self, fp, *args, **kwargs):
        real_save(self, fp, *args, **kwargs)
        Path(fp).write_bytes(Path(fp).read_bytes()[:20])  # truncated, as by a full disk
        raise OSError("No space left on device")

    monkeypatch.setattr(Image.Image, "save", dies_half_way)
    assert main(["render", str(svg), "--png", str(out)]) == 2
    assert "No space left" in capsys.readouterr().err
    assert out.read_bytes() == b"previous"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["edited.svg", "out.png"]
