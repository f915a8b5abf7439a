"""Edge-preserving smoothing with the guided filter (He et al.), its box means from torchsat.

The image (the shipped ``torchsat/data/courtyard.exr`` by default, or anything OpenImageIO reads,
through :mod:`torchsat.io`) is tone-mapped to display values, given Gaussian noise (``--noise``),
and filtered with itself as the colour guide (``torchsat.guided_filter(noisy, noisy, r, eps)``):
flat regions are smoothed, edges stronger than ``sqrt(eps)`` survive. Written: a three-panel PNG
(noisy input, guided filter, a box filter of the same radius for comparison) to
``out/guided_filter.png`` and ``docs/images/guided_filter.png``. Printed: the timings and the
noise left in each panel (RMS difference to the clean image).

Example::

    python examples/guided_filter.py
    python examples/guided_filter.py --radius 4 --eps 1e-3 --noise 0.05
    python examples/guided_filter.py --downsample 2 --radius 3      # the README picture
"""

from __future__ import annotations

import argparse
import time
from importlib.resources import files
from pathlib import Path

import torch

import torchsat
from torchsat import io as tio

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_INPUT = files("torchsat") / "data" / "courtyard.exr"  # shipped with the package (CC0)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    parser.add_argument("--input", default=str(DEFAULT_INPUT), help="image (any format OpenImageIO reads)")
    parser.add_argument("--radius", type=float, default=6.0, help="He et al.'s window radius r (2r+1 pixels)")
    parser.add_argument("--eps", type=float, default=4e-3, help="regularisation (edges above sqrt(eps) survive)")
    parser.add_argument("--noise", type=float, default=0.06, help="standard deviation of the added noise")
    parser.add_argument("--border", default="reflect", help="box_filter border mode")
    parser.add_argument("--seed", type=int, default=0, help="noise seed")
    parser.add_argument("--downsample", type=int, default=1, help="average-pool the image by this factor first")
    parser.add_argument("--out", type=Path, default=ROOT / "out" / "guided_filter.png", help="output PNG")
    parser.add_argument(
        "--docs", type=str, default=str(ROOT / "docs" / "images" / "guided_filter.png"), help="README copy; '' to skip"
    )
    args = parser.parse_args(argv)
    if args.radius < 0 or args.eps <= 0 or args.noise < 0 or args.downsample < 1:
        parser.error("--radius must be >= 0, --eps > 0, --noise >= 0 and --downsample >= 1")
    return args


def main(argv: list[str] | None = None) -> dict[str, float]:
    """Run the example; return the RMS errors and timings."""
    args = parse_args(argv)
    image = tio.read_image(args.input)[:3]
    if image.shape[0] == 1:
        image = image.expand(3, -1, -1)
    operator = "reinhard" if float(image.max()) > 1 else "clamp"
    clean = tio.tonemap(image, operator=operator).unsqueeze(0)  # display values in [0, 1]
    clean = torch.nn.functional.avg_pool2d(clean, args.downsample) if args.downsample > 1 else clean
    g = torch.Generator().manual_seed(args.seed)
    noisy = clean + args.noise * torch.randn(clean.shape, generator=g)
    t0 = time.perf_counter()
    guided = torchsat.guided_filter(noisy, noisy, args.radius, args.eps, border=args.border)
    t_guided = time.perf_counter() - t0
    t0 = time.perf_counter()
    boxed = torchsat.box_filter(noisy, args.radius + 0.5, border=args.border)
    t_box = time.perf_counter() - t0

    def rms(x: torch.Tensor) -> float:
        return float((x - clean).square().mean().sqrt())

    gap = torch.ones(1, 3, clean.shape[-2], max(2, clean.shape[-1] // 100))
    figure = torch.cat([noisy, gap, guided, gap, boxed], -1)[0].clamp(0, 1)
    written = [args.out] + ([Path(args.docs)] if args.docs else [])
    for path in written:
        tio.write_image(path, tio.srgb_decode(figure), operator="clamp")
    h, w = clean.shape[-2:]
    print(f"image {w} x {h} x 3 float32, noise sigma {args.noise}, r = {args.radius:g}, eps = {args.eps:g}")
    print(f"RMS error: noisy {rms(noisy):.4f}, guided filter {rms(guided):.4f}, box filter {rms(boxed):.4f}")
    print(f"guided_filter {1e3 * t_guided:.1f} ms, box_filter {1e3 * t_box:.1f} ms ({torch.get_num_threads()} threads)")
    print("wrote " + ", ".join(str(p) for p in written))
    return {"rms_noisy": rms(noisy), "rms_guided": rms(guided), "rms_box": rms(boxed), "guided_s": t_guided}


if __name__ == "__main__":
    main()
