"""Checkpoints: checksummed, refused when damaged, one clear line for every bad file."""

from __future__ import annotations

import hashlib
import io
import re

import pytest
import torch

from vecsketch import SketchConfig, VideoSketcher
from vecsketch.checkpoint import FORMAT, load_checkpoint, save_checkpoint
from vecsketch.data import synthetic_clip

pytestmark = pytest.mark.filterwarnings("ignore:no CLIP weights")

CORRUPTED = "is corrupted: its checksum does not match"


def _flip_inside(path, data: bytes) -> None:
    """Flip one bit in the middle of the (unique) occurrence of ``data`` in the file."""
    raw = bytearray(path.read_bytes())
    at = raw.find(data)
    assert at >= 0 and raw.find(data, at + 1) < 0, "the tensor's bytes must appear once"
    raw[at + len(data) // 2] ^= 0x04
    path.write_bytes(bytes(raw))


@pytest.fixture(scope="module")
def sketch_checkpoint(tmp_path_factory):
    """A real ``sketch.pt`` written by VideoSketcher.fit (frame-wise: no atlas needed)."""
    folder = tmp_path_factory.mktemp("run")
    clip = synthetic_clip(frames=3, size=32, seed=2)
    cfg = SketchConfig(num_strokes=5, steps=2, warmup_steps=2, frames_per_step=2,
                       progress=False, frame_wise=True, checkpoint_every=1)  # fmt: skip
    video = VideoSketcher(cfg).fit(clip, checkpoint_dir=folder)
    return folder / "sketch.pt", clip, cfg, video


def test_round_trip_is_exact_and_the_file_carries_the_digest(tmp_path):
    state = {
        "points": torch.randn(3, 4, 4, 2, dtype=torch.float64),
        "rng": torch.Generator().manual_seed(5).get_state(),
        "nested": {"step": 7, "history": [{"loss": 0.25}], "name": "x", "none": None},
    }
    path = save_checkpoint(tmp_path / "a.pt", state)
    back = load_checkpoint(path)
    assert back.keys() == state.keys() and back["nested"] == state["nested"]
    assert torch.equal(back["points"], state["points"]) and torch.equal(back["rng"], state["rng"])
    # The digest is over torch.save(state)'s bytes, recomputed here independently.
    outer = torch.load(path, weights_only=True)
    assert outer["format"] == FORMAT and set(outer) == {"format", "sha256", "payload"}
    payload = outer["payload"].numpy().tobytes()
    assert hashlib.sha256(payload).hexdigest() == outer["sha256"]
    assert torch.equal(
        torch.load(io.BytesIO(payload), weights_only=True)["points"], state["points"]
    )


def test_flipped_byte_in_a_width_of_a_real_sketch_checkpoint_is_refused(
    sketch_checkpoint, tmp_path
):
    path, clip, cfg, video = sketch_checkpoint
    good = load_checkpoint(path)  # untouched: loads
    widths = good["widths"]
    assert widths.shape == (3, 5) and torch.isfinite(widths).all()
    bad = tmp_path / "sketch.pt"
    bad.write_bytes(path.read_bytes())
    _flip_inside(bad, widths.numpy().tobytes())
    with pytest.raises(ValueError, match=f"checkpoint {bad} {CORRUPTED}.*delete it or restore it"):
        load_checkpoint(bad)
    # The resuming run refuses it too, instead of continuing with a wrong width.
    with pytest.raises(ValueError, match=CORRUPTED):
        VideoSketcher(cfg).fit(clip, checkpoint_dir=tmp_path, resume=True)
    # And the untouched file still resumes to the same result.
    again = VideoSketcher(cfg).fit(clip, checkpoint_dir=path.parent, resume=True)
    assert torch.equal(again.points, video.points)


def test_digest_or_header_damage_is_refused(tmp_path):
    path = save_checkpoint(tmp_path / "a.pt", {"w": torch.arange(8.0)})
    outer = torch.load(path, weights_only=True)
    forged = dict(outer, sha256="0" * 64)
    torch.save(forged, path)
    with pytest.raises(ValueError, match=CORRUPTED):
        load_checkpoint(path)
    renamed = {"formbt": outer["format"], "sha256": outer["sha256"], "payload": outer["payload"]}
    torch.save(renamed, path)  # one damaged key name is damage, not an old unchecked file
    with pytest.raises(ValueError, match="is corrupted: its header is damaged"):
        load_checkpoint(path)
    torch.save(dict(outer, payload=outer["payload"].float()), path)
    with pytest.raises(ValueError, match="is corrupted: its checksum or payload"):
        load_checkpoint(path)
    torch.save(dict(outer, format="vecsketch.checkpoint/9"), path)
    with pytest.raises(ValueError, match="format is 'vecsketch.checkpoint/9'.*newer"):
        load_checkpoint(path)


def test_old_checkpoints_without_a_digest_still_load(tmp_path):
    state = {"points": torch.randn(2, 3), "step": 4}
    torch.save(state, tmp_path / "old.pt")  # what save_checkpoint wrote before the digest
    back = load_checkpoint(tmp_path / "old.pt")
    assert torch.equal(back["points"], state["points"]) and back["step"] == 4


@pytest.mark.parametrize(
    "content, reason",
    [
        (b"", "the file is empty \\(0 bytes\\)"),
        ("half", "it is damaged or not a checkpoint \\(PytorchStreamReader failed"),
        (b"step: 3\nloss: 0.1\n", "the file is text, not a checkpoint \\(it begins 'step: 3"),
        (b"<!DOCTYPE html><html><body>502</body></html>",
         "this looks like an HTML page, not a checkpoint \\(a failed download\\?\\)"),
        (bytes(range(256)) * 2, "it is damaged or not a checkpoint"),
    ],
    ids=["zero-byte", "truncated", "text", "html", "binary"],
)  # fmt: skip
def test_bad_files_give_one_clear_line(tmp_path, content, reason):
    path = tmp_path / "sketch.pt"
    if content == "half":
        save_checkpoint(path, {"w": torch.randn(1000)})
        content = path.read_bytes()[: path.stat().st_size // 2]
    path.write_bytes(content)
    with pytest.raises(ValueError) as info:
        load_checkpoint(path)
    msg = str(info.value)
    assert "\n" not in msg and msg.startswith(f"cannot read checkpoint {path}: ")
    assert "weights_only" not in msg and "safe_globals" not in msg  # never suggest unsafe loading
    assert re.search(reason, msg), msg


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="checkpoint not found"):
        load_checkpoint(tmp_path / "absent.pt")
