"""SketchVideo files: every damaged or foreign file is one clear ValueError naming the file."""

from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest
import torch

from vecsketch import SketchVideo


def _video() -> SketchVideo:
    g = torch.Generator().manual_seed(0)
    pts = torch.rand(3, 4, 4, 2, generator=g, dtype=torch.float64) * 20
    widths = torch.rand(3, 4, generator=g, dtype=torch.float64) + 1
    colors = torch.rand(4, 4, generator=g, dtype=torch.float64)
    return SketchVideo(pts, widths, colors, 20, 24, 12.0, {"note": "x"})


def _header(**changes) -> dict:
    h = dict(format="vecsketch.SketchVideo", version=1, height=20, width=24, fps=12.0, meta={},
             dtype="float64")  # fmt: skip
    h.update(changes)
    return {k: v for k, v in h.items() if v is not None}


def _npz(path, header, **arrays):
    v = _video()
    base = dict(points=v.points.numpy(), widths=v.widths.numpy(), colors=v.colors.numpy())
    base.update(arrays)
    base = {k: a for k, a in base.items() if a is not None}
    with open(path, "wb") as f:
        np.savez(f, header=np.array(json.dumps(header)), **base)
    return path


def _refused(path, reason: str) -> str:
    with pytest.raises(ValueError) as info:
        SketchVideo.load(path)
    msg = str(info.value)
    assert "\n" not in msg and msg.startswith(f"cannot read sketch video {path}: "), msg
    assert re.search(reason, msg), msg
    return msg


def test_good_files_round_trip_exactly(tmp_path):
    v = _video()
    for suffix in (".npz", ".json"):
        back = SketchVideo.load(v.save(tmp_path / f"v{suffix}"))
        assert torch.equal(back.points, v.points) and torch.equal(back.colors, v.colors)
        assert (back.height, back.width, back.fps, back.meta) == (20, 24, 12.0, {"note": "x"})
    # The test's hand-made files are good files too, so the refusals below are about one change.
    assert SketchVideo.load(_npz(tmp_path / "mine.npz", _header())).num_strokes == 4


def test_zero_byte_truncated_and_bit_flipped_npz(tmp_path):
    v = _video()
    good = v.save(tmp_path / "good.npz").read_bytes()
    empty = tmp_path / "empty.npz"
    empty.write_bytes(b"")
    _refused(empty, r"the file is empty \(0 bytes\)")
    for cut in (len(good) // 2, len(good) - 10, 30):
        short = tmp_path / f"short{cut}.npz"
        short.write_bytes(good[:cut])
        _refused(short, r"it is damaged \(")
    flipped = bytearray(good)
    at = flipped.find(v.points.numpy().tobytes())
    assert at > 0
    flipped[at + 100] ^= 0x01  # one bit of one coordinate: the zip's CRC-32 no longer matches
    (tmp_path / "flip.npz").write_bytes(bytes(flipped))
    _refused(tmp_path / "flip.npz", r"it is damaged \(.*CRC")


def test_foreign_files_named_npz(tmp_path):
    page = tmp_path / "page.npz"
    page.write_bytes(b"\n<!DOCTYPE html>\n<html><body>Not Found</body></html>")
    _refused(page, r"this looks like an HTML page, not a sketch video \(a failed download\?\)")
    text = tmp_path / "notes.npz"
    text.write_text("points: 1 2 3\n")
    _refused(text, r"the file is text, not a sketch video \(it begins 'points: 1 2 3'\)")
    binary = tmp_path / "noise.npz"
    binary.write_bytes(bytes(range(256)))
    _refused(binary, r"it is not an .npz archive")
    npy = tmp_path / "array.npz"
    with open(npy, "wb") as f:
        np.save(f, np.zeros(3))  # a .npy, not a .npz
    _refused(npy, r"it is not an .npz archive \(it begins b'\\x93NUM'")


@pytest.mark.parametrize(
    "header, arrays, reason",
    [
        ([1, 2], {}, r"its header is a JSON list, expected an object"),
        ("just text", {}, r"its header is a JSON str, expected an object"),
        (_header(format="other"), {}, r"not a vecsketch sketch video \(format 'other'\)"),
        (_header(height=None), {}, r"header's 'height' must be a whole number >= 1, got None"),
        (_header(width="24"), {}, r"header's 'width' must be a whole number >= 1, got '24'"),
        (_header(fps=0), {}, r"header's 'fps' must be a number > 0, got 0"),
        (_header(meta=[1]), {}, r"header's 'meta' must be an object, got list"),
        (_header(), {"points": np.zeros((3, 4, 2))}, r"points must have shape \(T, N, 4, 2\)"),
        (_header(), {"widths": np.zeros((3, 5))}, r"widths must have shape \(3, 4\)"),
        (_header(), {"points": np.zeros((3, 4, 4, 2), np.int64)}, r"'points' array has dtype int64"),
        (_header(), {"colors": None}, r"it has no 'colors' array"),
    ],
    ids=["list", "string", "format", "no-height", "width-str", "fps-0", "meta-list",
         "points-shape", "widths-shape", "points-int", "no-colors"],
)  # fmt: skip
def test_bad_headers_and_arrays(tmp_path, header, arrays, reason):
    _refused(_npz(tmp_path / "bad.npz", header, **arrays), reason)


def test_header_that_is_not_a_string_or_not_json(tmp_path):
    path = tmp_path / "h.npz"
    v = _video()
    np.savez(path, header=np.arange(3), points=v.points.numpy(), widths=v.widths.numpy(),
             colors=v.colors.numpy())  # fmt: skip
    _refused(path, r"its 'header' array is int64 \(3,\), expected a string")
    np.savez(path, header=np.array("{not json"), points=v.points.numpy(),
             widths=v.widths.numpy(), colors=v.colors.numpy())  # fmt: skip
    _refused(path, r"it is damaged \(Expecting property name")


def test_pickled_arrays_are_refused_not_loaded(tmp_path):
    path = tmp_path / "obj.npz"
    v = _video()
    np.savez(path, header=np.array(json.dumps(_header())), points=np.array([{}], dtype=object),
             widths=v.widths.numpy(), colors=v.colors.numpy())  # fmt: skip
    _refused(path, r"it is damaged \(Object arrays cannot be loaded when allow_pickle=False")


def test_bad_json_files(tmp_path):
    v = _video()
    good = v.save(tmp_path / "good.json").read_text()
    cut = tmp_path / "cut.json"
    cut.write_text(good[: len(good) // 2])
    _refused(cut, r"it is damaged \(")  # a JSON sketch is text: not called 'a text file'
    empty = tmp_path / "empty.json"
    empty.write_text("")
    _refused(empty, r"the file is empty \(0 bytes\)")
    listed = tmp_path / "list.json"
    listed.write_text("[1, 2, 3]")
    _refused(listed, r"its header is a JSON list, expected an object")
    doc = json.loads(good)
    for change, reason in [
        ({"points": [[[[1, 2]] * 4]] * 2 + [[1]]}, r"its 'points' is not an array of numbers"),
        ({"widths": [["a"] * 4] * 3}, r"its 'widths' is not an array of numbers"),
        ({"dtype": "os"}, r"its 'dtype' must be one of \['float32', 'float64'\], got 'os'"),
        ({"colors": None}, r"colors must have shape \(4, 4\), got \(\)"),
    ]:
        path = tmp_path / "bad.json"
        path.write_text(json.dumps(dict(doc, **change)))
        _refused(path, reason)
    del doc["widths"]
    (tmp_path / "bad.json").write_text(json.dumps(doc))
    _refused(tmp_path / "bad.json", r"it has no 'widths' list")
    (tmp_path / "bin.json").write_bytes(b"\xff\xfe\x00garbage")
    _refused(tmp_path / "bin.json", r"it is damaged \(")


def test_missing_file_and_wrong_suffix(tmp_path):
    with pytest.raises(FileNotFoundError, match="sketch video file not found"):
        SketchVideo.load(tmp_path / "absent.npz")
    (tmp_path / "v.txt").write_text("x")
    with pytest.raises(ValueError, match="must end in .npz or .json"):
        SketchVideo.load(tmp_path / "v.txt")


@pytest.mark.parametrize("fps", [math.inf, -math.inf, math.nan, 0.0, -1, True, "24"])
def test_sketch_video_refuses_a_frame_rate_that_is_not_finite_and_positive(fps):
    points = torch.zeros(2, 1, 4, 2)
    with pytest.raises(ValueError, match="fps must be a finite number > 0"):
        SketchVideo(points, torch.ones(2, 1), torch.zeros(1, 4), 8, 8, fps)


def test_sketch_video_takes_numpy_frame_rates():
    video = SketchVideo(torch.zeros(2, 1, 4, 2), torch.ones(2, 1), torch.zeros(1, 4), 8, 8,
                        np.float32(12.5))
    assert video.fps == 12.5 and type(video.fps) is float
