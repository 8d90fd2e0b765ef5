"""Fit cubic Bézier strokes to a target image and write the result as SVG and PNG.

    python examples/fit_strokes.py --out out/fit            # built-in target, ~10 s on 2 cores
    python examples/fit_strokes.py --target photo.png --strokes 128 --steps 400 --out out/photo
    python examples/fit_strokes.py --backend torch          # the tensor path instead of numba

Every step renders all strokes with ``vecsketch.render_strokes`` and moves their control points
down the gradient of a multi-scale image loss (the blur pyramid lets a stroke feel a target edge
from a distance). Writes ``strokes.svg``, ``result.png`` (target | initial | fitted) and prints
where they are.
"""

from __future__ import annotations

import argparse
import math
import os
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402
from PIL import Image  # noqa: E402
from tqdm import tqdm  # noqa: E402

import vecsketch.raster  # noqa: E402
from vecsketch import render_strokes, save_svg  # noqa: E402


def builtin_target(size: int) -> torch.Tensor:
    """A line drawing made of our own strokes: a sun over hills and a house. (3, H, W) in [0, 1]."""
    s = size / 128.0
    strokes = []
    cx, cy, r = 36 * s, 34 * s, 14 * s
    k = 0.5523 * r  # four cubic quarter circles
    for (ax, ay), (bx, by) in [
        ((1, 0), (0, 1)),
        ((0, 1), (-1, 0)),
        ((-1, 0), (0, -1)),
        ((0, -1), (1, 0)),
    ]:
        strokes.append([[cx + r * ax, cy + r * ay], [cx + r * ax + k * bx, cy + r * ay + k * by],
                        [cx + r * bx + k * ax, cy + r * by + k * ay], [cx + r * bx, cy + r * by]])  # fmt: skip
    for i in range(8):  # rays
        a = i * math.pi / 4
        p0 = [cx + 19 * s * math.cos(a), cy + 19 * s * math.sin(a)]
        p3 = [cx + 25 * s * math.cos(a), cy + 25 * s * math.sin(a)]
        strokes.append([p0, [(2 * p0[0] + p3[0]) / 3, (2 * p0[1] + p3[1]) / 3],
                        [(p0[0] + 2 * p3[0]) / 3, (p0[1] + 2 * p3[1]) / 3], p3])  # fmt: skip
    strokes.append(
        [[4 * s, 96 * s], [40 * s, 70 * s], [70 * s, 110 * s], [124 * s, 84 * s]]
    )  # hills
    for (x0, y0), (x1, y1) in [((78, 84), (78, 60)), ((78, 60), (112, 60)), ((112, 60), (112, 80)),
                               ((74, 62), (95, 44)), ((95, 44), (116, 62))]:  # fmt: skip
        a, b = [x0 * s, y0 * s], [x1 * s, y1 * s]
        strokes.append([a, [(2 * a[0] + b[0]) / 3, (2 * a[1] + b[1]) / 3],
                        [(a[0] + 2 * b[0]) / 3, (a[1] + 2 * b[1]) / 3], b])  # fmt: skip
    P = torch.tensor(strokes, dtype=torch.float32)
    return render_strokes(P, 2.5 * s, height=size, width=size)


def load_target(path: str, size: int) -> torch.Tensor:
    img = Image.open(path).convert("L").resize((size, size), Image.LANCZOS)
    g = torch.from_numpy(np.asarray(img, dtype=np.float32) / 255.0)
    return g.expand(3, -1, -1).contiguous()


def multiscale_loss(img: torch.Tensor, target: torch.Tensor, levels: int = 4) -> torch.Tensor:
    """Sum of MSEs over an average-pooled pyramid: coarse levels give gradients reach."""
    loss = img.new_zeros(())
    a, b = img[None], target[None]
    for _ in range(levels):
        loss = loss + F.mse_loss(a, b)
        a, b = F.avg_pool2d(a, 2), F.avg_pool2d(b, 2)
    return loss


def random_strokes(n: int, target: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """n short random-walk strokes (CLIPasso-style: each control point within 5 % of the last),
    started at pixels drawn with probability proportional to the target's darkness."""
    size = target.shape[-1]
    ink = (1.0 - target.mean(0)).clamp_min(0).reshape(-1) + 1e-3
    idx = torch.multinomial(ink, n, replacement=False, generator=generator)
    start = torch.stack(((idx % size).float() + 0.5, (idx // size).float() + 0.5), -1)[:, None]
    steps = (torch.rand(n, 3, 2, generator=generator) * 2 - 1) * 0.05 * size
    return torch.cat([start, start + steps.cumsum(1)], 1)


def main(argv: list[str] | None = None) -> Path:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--target", help="image to fit (grey levels); default: a built-in drawing")
    ap.add_argument("--out", default="out/fit_strokes", help="output folder")
    ap.add_argument("--size", type=int, default=128, help="canvas size in pixels")
    ap.add_argument("--strokes", type=int, default=48)
    ap.add_argument("--steps", type=int, default=250)
    ap.add_argument("--width", type=float, default=2.5, help="stroke width in pixels")
    ap.add_argument("--lr", type=float, default=0.6, help="Adam step on control points (pixels)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--backend", default="auto", choices=vecsketch.raster.BACKENDS,
                    help="rasterizer: compiled CPU kernels (numba), tensor path, or auto")  # fmt: skip
    args = ap.parse_args(argv)
    vecsketch.raster.set_backend(args.backend)

    torch.set_num_threads(1)  # small ops: one thread is fastest on 2-vCPU machines (benchmarks/)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    target = load_target(args.target, args.size) if args.target else builtin_target(args.size)
    g = torch.Generator().manual_seed(args.seed)
    points = random_strokes(args.strokes, target, g).requires_grad_()
    initial = render_strokes(points.detach(), args.width, height=args.size, width=args.size)
    opt = torch.optim.Adam([points], lr=args.lr)
    t0 = time.perf_counter()
    bar = tqdm(range(args.steps), desc="fitting strokes", unit="step")
    for step in bar:
        img = render_strokes(points, args.width, height=args.size, width=args.size)
        loss = multiscale_loss(img, target)
        opt.zero_grad()
        loss.backward()
        opt.step()
        with torch.no_grad():
            points.clamp_(-0.1 * args.size, 1.1 * args.size)
        if step % 10 == 0:
            bar.set_postfix(loss=f"{loss.item():.5f}")
    final = render_strokes(points.detach(), args.width, height=args.size, width=args.size)
    svg = save_svg(out / "strokes.svg", points.detach(), args.width, height=args.size,
                   width=args.size, background="white")  # fmt: skip
    panel = torch.cat([target, initial, final], dim=2).clamp(0, 1)
    png = out / "result.png"
    Image.fromarray((panel.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)).save(png)
    print(f"fitted {args.strokes} strokes in {time.perf_counter() - t0:.1f} s, "
          f"loss {multiscale_loss(final, target).item():.5f} "
          f"(initial {multiscale_loss(initial, target).item():.5f})")  # fmt: skip
    print(f"wrote {svg}\nwrote {png}  (target | initial | fitted)")
    return out


if __name__ == "__main__":
    main()
