"""All metrics of a sketch video in one call, and the benchmark's table.

``evaluate`` returns plain floats under fixed keys (:data:`METRICS` documents them), so that a
benchmark can collect one dict per method and print them with :func:`format_table`::

    rows = [{"method": "ours", **evaluate(video, clip)},
            {"method": "Canny", **evaluate(canny_sketch(clip), clip)}]
    print(format_table(rows))
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from vecsketch._checks import describe
from vecsketch.metrics.fidelity import (
    DEFAULT_CANNY,
    DEFAULT_ON_OBJECT_DILATE,
    chamfer_fidelity,
    clip_similarity,
    on_object,
)
from vecsketch.metrics.region import DEFAULT_DILATE
from vecsketch.metrics.temporal import DEFAULT_FLICKER_BLUR, flicker, flicker_ratio, stroke_jitter

# default_motion is re-exported: it was defined here.
from vecsketch.motion import as_motion, default_motion
from vecsketch.sketch_video import SketchVideo
from vecsketch.video import Clip

#: key -> (column header, "lower" / "higher" is better, meaning).
METRICS: dict[str, tuple[str, str, str]] = {
    "flicker": ("flicker", "lower", "mean |ink change| per masked pixel after motion (0..1)"),
    "flicker_rel": ("flicker rel", "lower", "ink change / ink present, in [0, 1]"),
    "flicker_dis": ("flicker DIS", "lower", "issue 16's flicker against DIS flow (the sketcher's)"),
    "flicker_farneback": ("flicker FB", "lower", "issue 16's flicker against Farneback flow"),
    "jitter": ("jitter px", "lower", "mean control-point error vs the motion, pixels"),
    "jitter_median": ("jitter med px", "lower", "median control-point error, pixels"),
    "jitter_visible": ("jitter vis px", "lower", "mean control-point error, visible strokes only"),
    "chamfer": ("chamfer px", "lower", "symmetric chamfer distance to Canny edges, pixels"),
    "chamfer_s2e": ("sketch->edge px", "lower", "ink pixels' distance to edges (precision)"),
    "chamfer_e2s": ("edge->sketch px", "lower", "edge pixels' distance to ink (recall)"),
    "edge_recall": ("edge recall", "higher", "object edge pixels within 3 px of ink"),
    "edge_recall_worst": ("recall worst", "higher", "edge recall in the worst frame"),
    "on_object": ("on-object", "higher", "ink on the object (mask + 8 px), mean over frames"),
    "on_object_worst": ("on-object worst", "higher", "ink on the object in the worst frame"),
    "clip": ("CLIP cos", "higher", "cosine of CLIP embeddings, sketch vs frame"),
}


def evaluate(
    sketch_frames: torch.Tensor | SketchVideo,
    clip: Clip,
    *,
    points: torch.Tensor | None = None,
    motion: object = None,
    tower: torch.nn.Module | None = None,
    dilate: int = DEFAULT_DILATE,
    canny: tuple[float, float] = DEFAULT_CANNY,
    ink_threshold: float = 0.5,
    flicker_blur: float = DEFAULT_FLICKER_BLUR,
    on_object_dilate: int = DEFAULT_ON_OBJECT_DILATE,
    widths: torch.Tensor | None = None,
    flows: Sequence[str] = (),
) -> dict[str, float]:
    """Every metric that applies, as plain floats keyed as in :data:`METRICS`.

    Args:
        sketch_frames: rendered sketch (T, 3, H, W) in [0, 1], or a
            :class:`~vecsketch.sketch_video.SketchVideo` (rendered here; its points are used for
            jitter unless ``points`` is given).
        clip: the input clip (frames, masks; ground-truth affines on synthetic clips).
        points: (T, N, 4, 2) control points for stroke jitter; None (e.g. the Canny baseline):
            no jitter keys.
        motion: anything :func:`flicker` accepts; default :func:`default_motion` (clip)
            (affines when present, else DIS flow, which is computed here - pass it in to reuse).
        tower: a CLIP visual tower for the ``clip`` key; None: no ``clip`` key.
        dilate, canny, ink_threshold: as in :func:`flicker` / :func:`chamfer_fidelity`.
        flicker_blur: :func:`flicker`'s ``blur``.
        on_object_dilate: :func:`~vecsketch.metrics.on_object`'s ``dilate`` (with masks).
        widths: (T, N) stroke widths for the ``jitter_visible`` key (a ``SketchVideo``'s own
            are used unless given).
        flows: optical flows (``"dis"``, ``"farneback"``) to measure issue 16's
            :func:`flicker_ratio` against, one ``flicker_<flow>`` key each.

    Returns:
        ``{"flicker", "flicker_rel", ["flicker_dis", "flicker_farneback"], ["jitter",
        "jitter_median", ["jitter_visible"]], "chamfer", "chamfer_s2e", "chamfer_e2s",
        "edge_recall", "edge_recall_worst", ["on_object", "on_object_worst"], ["clip"]}`` ->
        float (per flow asked for; jitter with points, visible-stroke jitter with widths too;
        on-object with masks, clip with a tower).
    """
    if not isinstance(clip, Clip):
        raise TypeError(f"clip must be a vecsketch.video.Clip, got {describe(clip)}")
    if isinstance(flows, str) or not all(isinstance(f, str) for f in flows):
        raise TypeError(f"flows must be a sequence of flow names, got {describe(flows)}")
    if isinstance(sketch_frames, SketchVideo):
        if points is None:
            points = sketch_frames.points.detach()
            if widths is None:
                widths = sketch_frames.widths.detach()
        sketch_frames = sketch_frames.render()
    if not isinstance(sketch_frames, torch.Tensor):
        raise TypeError(
            f"sketch_frames must be a tensor (T, 3, H, W) or a SketchVideo, got "
            f"{describe(sketch_frames)}"
        )
    if tuple(sketch_frames.shape[-2:]) != (clip.height, clip.width) or (
        sketch_frames.dim() == 4 and sketch_frames.shape[0] != len(clip)
    ):
        raise ValueError(
            f"sketch_frames {tuple(sketch_frames.shape)} must match the clip: {len(clip)} frames "
            f"of {clip.height}x{clip.width}"
        )
    if motion is None:
        motion = default_motion(clip)
    m = as_motion(motion, num_frames=len(clip), height=clip.height, width=clip.width,
                  masks=clip.masks, dtype=clip.frames.dtype, device=clip.frames.device)  # fmt: skip
    out: dict[str, float] = {}
    fl = flicker(sketch_frames, motion=m, masks=clip.masks, dilate=dilate, blur=flicker_blur)
    out["flicker"] = fl.mean
    out["flicker_rel"] = fl.relative
    for name in flows:
        out[f"flicker_{name}"] = flicker_ratio(sketch_frames, clip, flow=name).mean
    if points is not None:
        # "jitter" keeps its meaning (every stroke) so that earlier tables stay comparable.
        jt = stroke_jitter(points, motion=m, masks=clip.masks, dilate=dilate, visible=False)
        out["jitter"] = jt.mean
        out["jitter_median"] = jt.median
        if widths is not None:
            jv = stroke_jitter(points, motion=m, masks=clip.masks, dilate=dilate,
                               widths=widths.to(points.device), visible=True)  # fmt: skip
            out["jitter_visible"] = jv.mean
    fd = chamfer_fidelity(sketch_frames, clip, canny=canny, dilate=dilate,
                          ink_threshold=ink_threshold)  # fmt: skip
    out["chamfer"] = fd.mean
    out["chamfer_s2e"] = fd.mean_sketch_to_edge
    out["chamfer_e2s"] = fd.mean_edge_to_sketch
    out["edge_recall"] = fd.mean_edge_recall
    out["edge_recall_worst"] = fd.worst_edge_recall
    if clip.masks is not None:
        oo = on_object(sketch_frames, clip.masks, dilate=on_object_dilate)
        out["on_object"] = oo.mean
        out["on_object_worst"] = oo.worst
    if tower is not None:
        out["clip"] = float(clip_similarity(sketch_frames, clip.frames, tower).double().mean())
    return out


def _cell(value: object, precision: int) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return str(value)
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return "nan" if math.isnan(value) else f"{value:.{precision}g}"
    if isinstance(value, torch.Tensor) and value.numel() == 1:
        return _cell(float(value), precision)
    return str(value)


def format_table(
    rows: Sequence[dict[str, object]],
    *,
    columns: Sequence[str] | None = None,
    precision: int = 4,
    legend: bool = True,
) -> str:
    """A plain-text table of methods x metrics.

    Args:
        rows: one dict per method: ``{"method": name, **evaluate(...)}`` (``"name"`` also works
            for the first column); extra keys become extra columns.
        columns: metric keys in the order to show; default every key seen, known metrics in
            :data:`METRICS` order first, then the others in order of appearance.
        precision: significant digits of floats.
        legend: add a line saying which direction is better for the known metrics.

    Returns:
        the table as a string (a missing value prints as ``-``).
    """
    if isinstance(rows, dict) or not isinstance(rows, Sequence):
        raise TypeError(f"rows must be a list of dicts, got {describe(rows)}")
    for i, r in enumerate(rows):
        if not isinstance(r, dict):
            raise TypeError(f"rows[{i}] must be a dict, got {describe(r)}")
    if isinstance(precision, bool) or not isinstance(precision, int) or precision < 1:
        raise ValueError(f"precision must be an int >= 1, got {precision!r}")
    label_key = "method"
    if columns is None:
        seen: list[str] = []
        for r in rows:
            for k in r:
                if k not in ("method", "name") and k not in seen:
                    seen.append(k)
        columns = [k for k in METRICS if k in seen] + [k for k in seen if k not in METRICS]
    headers = ["method"] + [METRICS[k][0] if k in METRICS else k for k in columns]
    body = [
        [str(r.get(label_key, r.get("name", f"row {i}")))]
        + [_cell(r.get(k), precision) for k in columns]
        for i, r in enumerate(rows)
    ]
    widths = [max(len(h), *(len(b[j]) for b in body)) if body else len(h)
              for j, h in enumerate(headers)]  # fmt: skip

    def line(cells: list[str]) -> str:
        # Names left-aligned, numbers right-aligned so that decimal places line up.
        return "  ".join(
            c.ljust(widths[0]) if j == 0 else c.rjust(widths[j]) for j, c in enumerate(cells)
        ).rstrip()

    lines = [line(headers), "  ".join("-" * wd for wd in widths)]
    lines += [line(b) for b in body]
    if legend:
        known = [k for k in columns if k in METRICS]
        higher = [METRICS[k][0] for k in known if METRICS[k][1] == "higher"]
        if known and higher:
            lines.append(f"(higher is better: {', '.join(higher)}; lower for the other metrics)")
        elif known:
            lines.append("(lower is better for every metric)")
    return "\n".join(lines)
