"""Optical flow against analytic motion, the consistency mask and the disk cache."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vecsketch import flow as flow_mod
from vecsketch.flow import FlowField, compute_flow, consistency_mask, sample_bilinear


def _texture(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """A smooth, non-periodic grey texture (analytic, so shifted copies are exact)."""
    v = (
        np.sin(0.37 * x + 0.11 * y)
        + np.sin(0.13 * x - 0.41 * y + 1.0)
        + 0.5 * np.sin(0.71 * x + 0.53 * y + 2.0)
        + 0.5 * np.cos(0.23 * x * 0.9 + 0.67 * y)
    )
    return 0.5 + v / 6.0


def _shifted_frames(
    shift: tuple[float, float], n: int = 3, h: int = 64, w: int = 80
) -> torch.Tensor:
    """Frame k shows the texture moved by k * shift pixels (content moves by +shift)."""
    ys, xs = np.meshgrid(np.arange(h) + 0.5, np.arange(w) + 0.5, indexing="ij")
    frames = []
    for k in range(n):
        g = _texture(xs - k * shift[0], ys - k * shift[1])
        frames.append(np.stack([g, 0.8 * g + 0.1, 1 - g]))
    return torch.from_numpy(np.stack(frames)).float()


@pytest.mark.parametrize("method", ["dis", "farneback"])
def test_translation_is_recovered(method, tmp_path):
    shift = (2.5, -1.5)
    frames = _shifted_frames(shift)
    f = compute_flow(frames, method=method, cache=False)
    assert isinstance(f, FlowField)
    assert f.forward.shape == (2, 2, 64, 80) and f.forward_mask.shape == (2, 1, 64, 80)
    inner = (slice(None), slice(None), slice(8, -8), slice(8, -8))
    fw = f.forward[inner]
    bw = f.backward[inner]
    err_f = (fw - torch.tensor(shift).view(1, 2, 1, 1)).norm(dim=1)
    err_b = (bw + torch.tensor(shift).view(1, 2, 1, 1)).norm(dim=1)
    assert err_f.median() < 0.1 and err_b.median() < 0.1
    # consistent inside
    assert f.forward_mask[inner].float().mean() > 0.95


def test_consistency_mask_analytic():
    h, w = 20, 30
    f_ab = torch.zeros(1, 2, h, w, dtype=torch.float64)
    f_ab[:, 0] = 3.0  # everything moves 3 px right
    f_ba = -f_ab.clone()
    m = consistency_mask(f_ab, f_ba)
    # kept except where x + 3 leaves the frame (x > w - 3 at pixel centres j + 0.5)
    assert m[0, 0, :, : w - 3].all() and not m[0, 0, :, w - 2 :].any()
    # a disagreeing backward flow (an occlusion) removes the pixels that land on it
    f_ba2 = f_ba.clone()
    f_ba2[:, 0, 5:10, 10:15] = 0.0  # in frame b, pixels x in [10, 15) do not go back
    m2 = consistency_mask(f_ab, f_ba2)
    # a-pixels landing at x + 3 in [10.5, 14.5] are inconsistent (bilinear: also 1 px around)
    assert not m2[0, 0, 6:9, 8:11].any()
    assert m2[0, 0, 6:9, 0:5].all() and m2[0, 0, 15:, :20].all()
    # threshold in pixels: a 0.5 px round-trip error passes at 1 px, fails at 0.25 px
    f_ba3 = f_ba + 0.5
    assert consistency_mask(f_ab, f_ba3, threshold=1.0)[0, 0, :, :20].all()
    assert not consistency_mask(f_ab, f_ba3, threshold=0.25).any()


def test_sample_bilinear_pixel_centres():
    field = torch.arange(12.0).view(1, 1, 3, 4)
    xy = torch.tensor([[[0.5, 0.5], [1.0, 0.5], [3.5, 2.5]]])
    out = sample_bilinear(field, xy)
    assert torch.allclose(out[0, :, 0], torch.tensor([0.0, 0.5, 11.0]), atol=1e-5)


def test_synthetic_clip_flow_matches_ground_truth():
    from vecsketch.data import synthetic_clip

    clip = synthetic_clip(frames=12, size=64, supersample=2)  # ~2 px, 4 deg per frame
    f = compute_flow(clip, cache=False)
    h, w = 64, 64
    ys, xs = torch.meshgrid(torch.arange(h) + 0.5, torch.arange(w) + 0.5, indexing="ij")
    p = torch.stack((xs, ys, torch.ones_like(xs)), 0).double().reshape(3, -1)

    def a3(a):
        return torch.cat((a, torch.tensor([[0.0, 0.0, 1.0]], dtype=a.dtype)))

    m = a3(clip.foreground_affine[1]) @ torch.linalg.inv(a3(clip.foreground_affine[0]))
    truth = (m @ p)[:2] - p[:2]
    inner = torch.nn.functional.max_pool2d((~clip.masks[0]).float()[None], 7, 1, 3)[0, 0] == 0
    err = (f.forward[0].reshape(2, -1).double() - truth).norm(dim=0)[inner.reshape(-1)]
    assert err.median() < 0.5


def test_cache_hit_does_not_recompute(tmp_path, monkeypatch):
    frames = _shifted_frames((1.0, 0.5), n=2, h=32, w=32)
    calls = []
    real = flow_mod.compute_pair_flows

    def counting(gray, method, **kw):
        calls.append(method)
        return real(gray, method, **kw)

    monkeypatch.setattr(flow_mod, "compute_pair_flows", counting)
    a = compute_flow(frames, cache_dir=tmp_path)
    assert calls == ["dis"] and len(list(tmp_path.glob("*.npz"))) == 1
    b = compute_flow(frames, cache_dir=tmp_path)
    assert calls == ["dis"]  # second call read the cache
    assert torch.equal(a.forward, b.forward) and torch.equal(a.backward_mask, b.backward_mask)
    # a different parameter or different frames miss the cache
    compute_flow(frames, cache_dir=tmp_path, threshold=0.5)
    compute_flow(frames.flip(0), cache_dir=tmp_path)
    assert len(calls) == 3
    # the environment variable picks the default folder
    monkeypatch.setenv("VECSKETCH_CACHE", str(tmp_path / "env"))
    compute_flow(frames)
    assert len(list((tmp_path / "env" / "flow").glob("*.npz"))) == 1


def _flip_a_bit(raw: bytes) -> bytes:
    out = bytearray(raw)
    out[len(out) // 2] ^= 0x10  # inside an array's data: the zip's CRC-32 no longer matches
    return bytes(out)


def _rewritten(raw: bytes, path, **changes) -> bytes:
    # A well-formed .npz whose arrays are changed (None drops one).
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    arrays.update(changes)
    with open(path, "wb") as f:
        np.savez(f, **{k: v for k, v in arrays.items() if v is not None})
    return path.read_bytes()


CORRUPTIONS = {
    "zero-bytes": lambda raw, path: b"",
    "truncated": lambda raw, path: raw[: len(raw) // 2],
    "truncated-end": lambda raw, path: raw[:-7],
    "bit-flip": lambda raw, path: _flip_a_bit(raw),
    "not-a-zip": lambda raw, path: b"broken",
    "npy": lambda raw, path: b"\x93NUMPY\x01\x00v\x00{'descr': '<f4'}",
    "html": lambda raw, path: b"<!DOCTYPE html><html></html>",
    "missing-key": lambda raw, path: _rewritten(raw, path, bm=None),
    "wrong-shape": lambda raw, path: _rewritten(raw, path, f=np.zeros((1, 2, 16, 15), np.float32)),
    "wrong-dtype": lambda raw, path: _rewritten(raw, path, fm=np.zeros((1, 1, 16, 16), np.uint8)),
    "nan-flow": lambda raw, path: _rewritten(
        raw, path, b=np.full((1, 2, 16, 16), np.nan, np.float32)
    ),
    "pickled": lambda raw, path: _rewritten(raw, path, f=np.array([None], dtype=object)),
}


@pytest.mark.parametrize("corrupt", list(CORRUPTIONS))
def test_corrupted_cache_is_recomputed_and_overwritten(tmp_path, monkeypatch, corrupt):
    frames = _shifted_frames((1.0, 0.0), n=2, h=16, w=16)
    truth = compute_flow(frames, cache=False)
    compute_flow(frames, cache_dir=tmp_path)
    (path,) = tmp_path.glob("*.npz")
    raw = path.read_bytes()
    path.write_bytes(CORRUPTIONS[corrupt](raw, path))
    assert path.read_bytes() != raw
    calls = []
    real = flow_mod.compute_pair_flows
    monkeypatch.setattr(flow_mod, "compute_pair_flows", lambda g, m, **kw: calls.append(m) or real(g, m, **kw))
    f = compute_flow(frames, cache_dir=tmp_path)
    assert calls == ["dis"]  # recomputed, not read
    for got, want in zip(
        (f.forward, f.backward, f.forward_mask, f.backward_mask),
        (truth.forward, truth.backward, truth.forward_mask, truth.backward_mask),
        strict=True,
    ):
        assert got.dtype == want.dtype and torch.equal(got, want)
    with np.load(path) as z:  # overwritten with a good entry...
        assert np.array_equal(z["f"], truth.forward.numpy())
        assert np.array_equal(z["bm"], truth.backward_mask.numpy())
    compute_flow(frames, cache_dir=tmp_path)
    assert calls == ["dis"]  # ...that the next run reads


def test_bad_input():
    with pytest.raises(ValueError, match="T >= 2"):
        compute_flow(torch.zeros(1, 3, 8, 8), cache=False)
    with pytest.raises(ValueError, match="method"):
        compute_flow(torch.zeros(2, 3, 8, 8), method="raft", cache=False)
    from vecsketch.flow import compute_pair_flows

    with pytest.raises(ValueError, match="method must be one of"):  # it ran Farneback instead
        compute_pair_flows(np.zeros((2, 8, 8), np.uint8), "raft")
    with pytest.raises(TypeError, match="float32 or float64"):
        compute_flow(torch.zeros(2, 3, 8, 8, dtype=torch.uint8), cache=False)
    with pytest.raises(ValueError, match="shape"):
        consistency_mask(torch.zeros(1, 2, 4, 4), torch.zeros(1, 2, 4, 5))


def test_missing_opencv_message(monkeypatch):
    import builtins

    real_import = builtins.__import__

    def fake(name, *args, **kwargs):
        if name == "cv2":
            raise ImportError("no cv2")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", fake)
    with pytest.raises(ImportError, match="pip install opencv-python-headless"):
        compute_flow(torch.zeros(2, 3, 8, 8), cache=False)


def test_the_flow_shows_a_bar_when_asked_and_computes_the_same(capsys):
    import numpy as np

    from vecsketch.flow import compute_pair_flows

    gray = (np.random.default_rng(0).random((3, 16, 16)) * 255).astype(np.uint8)
    quiet = compute_pair_flows(gray, "dis")
    assert "optical flow" not in capsys.readouterr().err
    shown = compute_pair_flows(gray, "dis", progress=True)
    assert "optical flow (dis)" in capsys.readouterr().err
    assert all(np.array_equal(a, b) for a, b in zip(quiet, shown, strict=True))
