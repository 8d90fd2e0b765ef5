"""load_clip against folders and videos written here, and its error cases."""

from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest
import torch
from PIL import Image

from vecsketch import video as video_mod
from vecsketch.video import (
    Clip,
    ClipReader,
    load_clip,
    mask_square,
    read_image,
    write_image,
    write_video,
)


def _frames(n: int, h: int, w: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.integers(0, 256, (n, h, w, 3), dtype=np.uint8)


def _write_folder(folder, frames: np.ndarray, ext: str = ".png", names=None) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for i, f in enumerate(frames):
        name = names[i] if names else f"{i:05d}{ext}"
        Image.fromarray(f).save(folder / name)


def _write_masks(folder, masks: np.ndarray) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for i, m in enumerate(masks):
        Image.fromarray((m * 255).astype(np.uint8)).save(folder / f"{i:05d}.png")


def test_folder_roundtrip_exact_png(tmp_path):
    f = _frames(4, 10, 12)
    _write_folder(tmp_path / "frames", f)
    clip = load_clip(tmp_path / "frames")
    assert isinstance(clip, Clip)
    assert clip.frames.shape == (4, 3, 10, 12) and clip.frames.dtype == torch.float32
    assert len(clip) == 4 and clip.height == 10 and clip.width == 12 and clip.masks is None
    expect = torch.from_numpy(f).permute(0, 3, 1, 2).float() / 255
    assert torch.equal(clip.frames, expect)


def test_sorted_by_name_and_max_frames(tmp_path):
    f = _frames(3, 6, 6)
    # written out of order; names sort as b < c < d
    _write_folder(tmp_path / "fr", f, names=["d.png", "b.png", "c.png"])
    clip = load_clip(tmp_path / "fr", max_frames=2)
    assert len(clip) == 2
    assert torch.equal(clip.frames[0], torch.from_numpy(f[1]).permute(2, 0, 1).float() / 255)
    assert torch.equal(clip.frames[1], torch.from_numpy(f[2]).permute(2, 0, 1).float() / 255)


def test_masks_threshold_and_size(tmp_path):
    f = _frames(2, 8, 8)
    _write_folder(tmp_path / "frames", f)
    (tmp_path / "masks").mkdir()
    for i in range(2):
        m = np.zeros((8, 8), np.uint8)
        m[2:5, 3:6] = 200  # > 127: foreground
        m[0, 0] = 127  # not foreground
        Image.fromarray(m).save(tmp_path / "masks" / f"{i:05d}.png")
    clip = load_clip(tmp_path / "frames", tmp_path / "masks")
    assert clip.masks.dtype == torch.bool and clip.masks.shape == (2, 1, 8, 8)
    assert int(clip.masks[0].sum()) == 9 and not clip.masks[0, 0, 0, 0]


def test_size_long_side_and_pair(tmp_path):
    _write_folder(tmp_path / "frames", _frames(2, 20, 40))
    assert load_clip(tmp_path / "frames", size=10).frames.shape == (2, 3, 5, 10)
    assert load_clip(tmp_path / "frames", size=(7, 9)).frames.shape == (2, 3, 7, 9)


def test_crop_mask_geometry_and_white_background(tmp_path):
    h, w = 40, 60
    f = np.full((3, h, w, 3), 30, np.uint8)
    masks = np.zeros((3, h, w), bool)
    masks[0, 10:20, 20:26] = True  # union box: rows 10..23, cols 20..31 -> 14 x 12
    masks[1, 14:24, 26:32] = True
    masks[2, 12:16, 22:24] = True
    _write_folder(tmp_path / "frames", f)
    _write_masks(tmp_path / "masks", masks)
    top, left, side = mask_square(masks)
    assert (top, left, side) == (10, 19, 14)  # square of the longer side, centred on the box
    clip = load_clip(tmp_path / "frames", tmp_path / "masks", crop="mask")
    assert clip.frames.shape == (3, 3, 14, 14)
    # inside the mask the frame colour survives; outside it is white
    m = clip.masks[:, 0]
    assert torch.equal(m[0], torch.from_numpy(masks[0, 10:24, 19:33]))
    assert torch.allclose(clip.frames.permute(0, 2, 3, 1)[m], torch.tensor(30 / 255))
    assert torch.all(clip.frames.permute(0, 2, 3, 1)[~m] == 1.0)
    clip224 = load_clip(tmp_path / "frames", tmp_path / "masks", crop="mask", size=224)
    assert clip224.frames.shape == (3, 3, 224, 224) and clip224.masks.shape == (3, 1, 224, 224)


def test_crop_mask_pads_white_past_the_border(tmp_path):
    h, w = 20, 30
    f = np.zeros((1, h, w, 3), np.uint8)
    masks = np.zeros((1, h, w), bool)
    masks[0, 0:20, 0:2] = True  # tall thin box at the left border: square extends left of x=0
    _write_folder(tmp_path / "frames", f)
    _write_masks(tmp_path / "masks", masks)
    clip = load_clip(tmp_path / "frames", tmp_path / "masks", crop="mask")
    assert clip.frames.shape == (1, 3, 20, 20)
    left_pad = 9  # (20 - 2) // 2 columns left of the frame
    assert torch.all(clip.frames[0, :, :, :left_pad] == 1.0)
    assert torch.all(clip.frames[0, :, :, left_pad : left_pad + 2] == 0.0)  # the object (black)
    assert not clip.masks[0, 0, :, :left_pad].any()


def test_fixed_crop_tuple(tmp_path):
    f = _frames(1, 10, 10)
    _write_folder(tmp_path / "frames", f)
    clip = load_clip(tmp_path / "frames", crop=(2, 3, 4, 5))
    assert torch.equal(
        clip.frames[0], torch.from_numpy(f[0, 2:6, 3:8]).permute(2, 0, 1).float() / 255
    )


def test_mp4_video(tmp_path):
    cv2 = pytest.importorskip("cv2")
    path = tmp_path / "clip.mp4"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 10.0, (32, 24))
    assert writer.isOpened()
    colours = [(0, 0, 255), (0, 255, 0), (255, 0, 0), (128, 128, 128), (20, 200, 90)]
    for c in colours:  # BGR solid frames: lossy codecs keep flat colours nearly exact
        writer.write(np.full((24, 32, 3), c, np.uint8))
    writer.release()
    clip = load_clip(path, max_frames=4)
    assert clip.frames.shape == (4, 3, 24, 32) and clip.fps == pytest.approx(10.0)
    rgb = clip.frames.mean(dim=(2, 3))
    expect = torch.tensor([c[::-1] for c in colours[:4]], dtype=torch.float32) / 255
    assert torch.allclose(rgb, expect, atol=0.04)
    # with masks: one per decoded frame
    _write_masks(tmp_path / "m", np.zeros((5, 24, 32), bool))
    assert load_clip(path, tmp_path / "m").masks.shape == (5, 1, 24, 32)


def test_write_video_and_image_roundtrip(tmp_path):
    frames = torch.rand(3, 3, 16, 16)
    p = write_video(tmp_path / "v.mp4", frames, fps=5)
    assert load_clip(p).frames.shape == (3, 3, 16, 16)
    write_image(tmp_path / "a.png", frames[0])
    back = load_clip(tmp_path, max_frames=1).frames[0]
    assert torch.allclose(back, frames[0], atol=0.5 / 255 + 1e-6)


# ----------------------------------------------------------------------------- errors


def test_missing_folder(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope"):
        load_clip(tmp_path / "nope")


def test_no_frames(tmp_path):
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "notes.txt").write_text("x")
    with pytest.raises(ValueError, match="no frames found in .*empty"):
        load_clip(tmp_path / "empty")


def test_frames_of_different_sizes(tmp_path):
    _write_folder(tmp_path / "f", _frames(1, 8, 8))
    Image.fromarray(_frames(1, 9, 8)[0]).save(tmp_path / "f" / "00001.png")
    with pytest.raises(ValueError, match="00001.png is 8x9"):
        load_clip(tmp_path / "f")


def test_unreadable_frame(tmp_path):
    _write_folder(tmp_path / "f", _frames(1, 8, 8))
    (tmp_path / "f" / "00001.png").write_bytes(b"not a png")
    with pytest.raises(ValueError, match="cannot read image .*00001.png"):
        load_clip(tmp_path / "f")


def _png_header_only(width: int, height: int) -> bytes:
    """A PNG whose header claims width x height RGB pixels, with almost no pixel data: what a
    decompression bomb looks like to a reader before it decodes."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        crc = struct.pack(">I", zlib.crc32(kind + data))
        return struct.pack(">I", len(data)) + kind + data + crc

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr)
            + chunk(b"IDAT", zlib.compress(b"\0" * 64)) + chunk(b"IEND", b""))  # fmt: skip


# Pillow raises above twice its limit (the first) and only warns between (the second); both are
# refused with the pixel count and vecsketch's limit.
BOMBS = {
    "100000x100000": (100_000, 100_000, "has 10,000,000,000 pixels"),
    "10000x9000": (10_000, 9_000, "is 10000x9000 = 90,000,000 pixels"),
}
LIMIT = "more than the limit of 89,478,485 \\(vecsketch.video.MAX_IMAGE_PIXELS\\)"


@pytest.mark.parametrize("bomb", list(BOMBS))
def test_decompression_bomb_frames_masks_and_images_are_refused(tmp_path, bomb):
    w, h, size = BOMBS[bomb]
    assert w * h > video_mod.MAX_IMAGE_PIXELS
    _write_folder(tmp_path / "f", _frames(2, 8, 8))
    (tmp_path / "f" / "00001.png").write_bytes(_png_header_only(w, h))
    with pytest.raises(ValueError, match=f"image .*00001.png {size}, {LIMIT}"):
        load_clip(tmp_path / "f")
    _write_folder(tmp_path / "g", _frames(2, 8, 8))
    _write_masks(tmp_path / "m", np.ones((2, 8, 8), bool))
    (tmp_path / "m" / "00000.png").write_bytes(_png_header_only(w, h))
    with pytest.raises(ValueError, match=f"mask .*00000.png {size}, {LIMIT}"):
        load_clip(tmp_path / "g", tmp_path / "m")
    single = tmp_path / "still.png"  # one picture as the source goes to OpenCV otherwise
    single.write_bytes(_png_header_only(w, h))
    with pytest.raises(ValueError, match=f"image .*still.png {size}, {LIMIT}"):
        load_clip(single)
    with pytest.raises(ValueError, match=f"image .*still.png {size}, {LIMIT}"):
        read_image(single)  # backgrounds


def test_video_frames_over_the_limit_are_refused_before_decoding(tmp_path, monkeypatch):
    frames = torch.rand(2, 3, 24, 32)
    path = write_video(tmp_path / "v.mp4", frames, fps=5)
    monkeypatch.setattr(video_mod, "MAX_IMAGE_PIXELS", 32 * 24 - 1)
    with pytest.raises(ValueError, match="video .*v.mp4 is 32x24 = 768 pixels, more than"):
        load_clip(path)
    monkeypatch.setattr(video_mod, "MAX_IMAGE_PIXELS", 32 * 24)
    assert load_clip(path).frames.shape == (2, 3, 24, 32)


def test_read_image(tmp_path):
    rgb = _frames(1, 6, 7)[0]
    Image.fromarray(np.dstack([rgb, np.full((6, 7), 9, np.uint8)])).save(tmp_path / "a.png")
    img = read_image(tmp_path / "a.png")  # RGBA: alpha dropped
    assert img.shape == (3, 6, 7) and img.dtype == torch.float32
    assert torch.equal(img, torch.from_numpy(rgb).permute(2, 0, 1).float() / 255)
    (tmp_path / "cut.png").write_bytes((tmp_path / "a.png").read_bytes()[:60])
    with pytest.raises(ValueError, match="cannot read image .*cut.png"):
        read_image(tmp_path / "cut.png")
    with pytest.raises(FileNotFoundError, match="image not found"):
        read_image(tmp_path / "absent.png")


def test_unreadable_video(tmp_path):
    p = tmp_path / "broken.mp4"
    p.write_bytes(b"garbage" * 10)
    with pytest.raises(ValueError, match="broken.mp4"):
        load_clip(p)


def test_mask_count_mismatch(tmp_path):
    _write_folder(tmp_path / "f", _frames(3, 8, 8))
    _write_masks(tmp_path / "m", np.zeros((2, 8, 8), bool))
    with pytest.raises(ValueError, match="2 masks in .* but 3 frames"):
        load_clip(tmp_path / "f", tmp_path / "m")


def test_mask_size_mismatch(tmp_path):
    _write_folder(tmp_path / "f", _frames(2, 8, 8))
    _write_masks(tmp_path / "m", np.zeros((2, 8, 9), bool))
    with pytest.raises(ValueError, match="mask .*00000.png is 9x8 but the frames are 8x8"):
        load_clip(tmp_path / "f", tmp_path / "m")


def test_mask_not_8bit(tmp_path):
    _write_folder(tmp_path / "f", _frames(1, 8, 8))
    (tmp_path / "m").mkdir()
    Image.fromarray(np.zeros((8, 8), np.uint16) + 1000).save(tmp_path / "m" / "00000.png")
    with pytest.raises(ValueError, match="00000.png must be an 8-bit image"):
        load_clip(tmp_path / "f", tmp_path / "m")


def test_crop_mask_without_masks_and_bad_crop(tmp_path):
    _write_folder(tmp_path / "f", _frames(1, 8, 8))
    with pytest.raises(ValueError, match="crop='mask' needs masks"):
        load_clip(tmp_path / "f", crop="mask")
    with pytest.raises(ValueError, match="crop must be"):
        load_clip(tmp_path / "f", crop="square")
    _write_masks(tmp_path / "m", np.zeros((1, 8, 8), bool))
    with pytest.raises(ValueError, match="every mask is empty"):
        load_clip(tmp_path / "f", tmp_path / "m", crop="mask")


def test_bad_arguments(tmp_path):
    _write_folder(tmp_path / "f", _frames(1, 8, 8))
    with pytest.raises(ValueError, match="max_frames"):
        load_clip(tmp_path / "f", max_frames=0)
    with pytest.raises(TypeError, match="size"):
        load_clip(tmp_path / "f", size="big")


def test_clip_validation():
    with pytest.raises(ValueError, match=r"\(T, 3, H, W\)"):
        Clip(frames=torch.zeros(2, 4, 4))
    with pytest.raises(TypeError, match="float32 or float64"):
        Clip(frames=torch.zeros(2, 3, 4, 4, dtype=torch.uint8))
    with pytest.raises(ValueError, match="masks must have shape"):
        Clip(frames=torch.zeros(2, 3, 4, 4), masks=torch.zeros(2, 1, 4, 5, dtype=torch.bool))
    with pytest.raises(TypeError, match="bool"):
        Clip(frames=torch.zeros(2, 3, 4, 4), masks=torch.zeros(2, 1, 4, 4))
    c = Clip(frames=torch.zeros(5, 3, 4, 4, dtype=torch.float64))
    assert len(c.subclip(1, 3)) == 2


def test_blackswan_paper_preprocessing():
    """The paper's input: first 50 frames, square crop around the masks, white outside, 224 px."""
    from vecsketch.data import shared_data_path

    root = shared_data_path("blackswan")
    raw = load_clip(root / "frames", root / "masks", max_frames=2)
    assert raw.frames.shape == (2, 3, 480, 854) and raw.masks.any()
    clip = load_clip(root / "frames", root / "masks", max_frames=50, crop="mask", size=224)
    assert clip.frames.shape == (50, 3, 224, 224) and clip.masks.shape == (50, 1, 224, 224)
    frac = clip.masks.float().mean()
    assert 0.1 < frac < 0.6
    # the union of the masks touches the square's sides along its longer extent
    union = clip.masks.any(0)[0]
    rows, cols = union.any(1).nonzero(), union.any(0).nonzero()
    assert max(int(rows[-1] - rows[0]), int(cols[-1] - cols[0])) >= 220
    # background is white away from the mask edges
    far = torch.nn.functional.max_pool2d(clip.masks[:, 0].float(), 5, 1, 2) == 0
    assert torch.all(clip.frames.permute(0, 2, 3, 1)[far] > 0.99)


# -- ClipReader: a chunk of frames at a time, the same frames as load_clip ------------------------


def _moving_masks(n: int, h: int, w: int) -> np.ndarray:
    """A blob that travels across the frame: each chunk's own union differs from the clip's."""
    masks = np.zeros((n, h, w), bool)
    for i in range(n):
        x = 4 + (w - 16) * i // max(n - 1, 1)
        masks[i, 8 + i % 3 : 16 + i % 3, x : x + 8] = True
    return masks


def test_clip_reader_folder_reads_what_load_clip_reads(tmp_path, monkeypatch):
    n, h, w = 12, 30, 44
    _write_folder(tmp_path / "frames", _frames(n, h, w, seed=3))
    _write_masks(tmp_path / "masks", _moving_masks(n, h, w))
    kw = dict(crop="mask", size=20)
    whole = load_clip(tmp_path / "frames", tmp_path / "masks", **kw)
    decoded = []
    real = video_mod._read_rgb
    monkeypatch.setattr(video_mod, "_read_rgb", lambda p: decoded.append(p) or real(p))
    reader = ClipReader(tmp_path / "frames", tmp_path / "masks", **kw)
    assert decoded == []  # opening reads headers and masks, never a frame
    assert (reader.num_frames, reader.height, reader.width, reader.fps) == (12, 20, 20, 24.0)
    for a, b in [(0, 5), (3, 9), (9, 12), (0, 12), (7, 8)]:
        decoded.clear()
        part = reader.read(a, b)
        assert len(decoded) == b - a  # only the frames asked for are decoded
        assert torch.equal(part.frames, whole.frames[a:b]) and torch.equal(part.masks, whole.masks[a:b])
    # The crop is the union of every mask, not of the chunk's: a chunk loaded on its own would
    # be cropped elsewhere.
    alone = load_clip(tmp_path / "frames", tmp_path / "masks", max_frames=4, **kw)
    assert not torch.equal(alone.frames, whole.frames[:4])
    capped = ClipReader(tmp_path / "frames", tmp_path / "masks", max_frames=4, **kw)
    assert len(capped) == 4 and torch.equal(capped.read().frames, alone.frames)


class _CountingCapture:
    """A cv2.VideoCapture that counts the frames it hands out (decoded and kept)."""

    def __init__(self, cap, counts):
        self.cap, self.counts = cap, counts

    def read(self):
        self.counts["read"] += 1
        return self.cap.read()

    def grab(self):
        self.counts["grab"] += 1
        return self.cap.grab()

    def __getattr__(self, name):
        return getattr(self.cap, name)


def test_clip_reader_video_reads_what_load_clip_reads(tmp_path, monkeypatch):
    import cv2

    path = tmp_path / "clip.mp4"  # written with OpenCV directly, as a user's file would be
    frames = _frames(20, 32, 48, seed=5)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 15.0, (48, 32))
    assert writer.isOpened()
    for f in frames:
        writer.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    writer.release()
    whole = load_clip(path, size=(16, 24))
    counts = {"read": 0, "grab": 0}
    real_open = video_mod._open_video

    def counting_open(p):
        cap, fps = real_open(p)
        return _CountingCapture(cap, counts), fps

    monkeypatch.setattr(video_mod, "_open_video", counting_open)
    with ClipReader(path, size=(16, 24)) as reader:
        assert (reader.num_frames, reader.height, reader.width, reader.fps) == (20, 16, 24, 15.0)
        counts.update(read=0, grab=0)
        for a, b in [(0, 6), (6, 13), (13, 20)]:  # sequential chunks: nothing decoded twice
            part = reader.read(a, b)
            assert torch.equal(part.frames, whole.frames[a:b])
        assert counts == {"read": 20, "grab": 0}
        counts.update(read=0, grab=0)
        part = reader.read(4, 9)  # backwards: reopened, frames 0-3 skipped, not kept
        assert torch.equal(part.frames, whole.frames[4:9])
        assert counts == {"read": 5, "grab": 4}
        assert torch.equal(reader.read(15, 17).frames, whole.frames[15:17])  # forwards again


def test_clip_reader_checks_inputs_and_ranges(tmp_path):
    _write_folder(tmp_path / "frames", _frames(4, 8, 8))
    _write_masks(tmp_path / "masks", np.ones((3, 8, 8), bool))
    with pytest.raises(ValueError, match="3 masks in .* but 4 frames"):
        ClipReader(tmp_path / "frames", tmp_path / "masks")
    with pytest.raises(ValueError, match="crop='mask' needs masks"):
        ClipReader(tmp_path / "frames", crop="mask")
    with pytest.raises(FileNotFoundError, match="nope"):
        ClipReader(tmp_path / "nope")
    reader = ClipReader(tmp_path / "frames")
    for a, b in [(2, 2), (-1, 2), (0, 5), (3, 1)]:
        with pytest.raises(ValueError, match=r"0 <= start < stop <= 4"):
            reader.read(a, b)
    with pytest.raises(TypeError, match="start must be a frame index"):
        reader.read(1.0, 2)
    Image.fromarray(_frames(1, 9, 8)[0]).save(tmp_path / "frames" / "00002.png")  # a new size
    with pytest.raises(ValueError, match="00002.png is 8x9"):
        ClipReader(tmp_path / "frames")
