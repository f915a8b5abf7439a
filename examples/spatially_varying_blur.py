"""Spatially varying box blur with a summed-area table (Hensley et al. 2005, Figure 1).

Every pixel gets its own box radius, read from a procedurally generated map, and costs the same
four table reads whatever the radius (:func:`torchsat.box_filter`). Two maps:

* ``dof`` (default): a depth-of-field-like blur for a ground plane seen from above: sharp on the
  focus row (``--focus``, a fraction of the height), growing linearly to ``--max-radius`` pixels
  away from it;
* ``radial``: sharp in the centre, radius growing with the squared distance from it.

The image is the HDR environment map shipped in ``torchsat/data/courtyard.exr`` (default), any
image OpenImageIO reads (``--input PATH``, through :mod:`torchsat.io`), or a procedural test
pattern (``--input pattern``: checkerboard, Siemens star, thin lines and text-like bars). HDR
images are filtered in linear light, so highlights bloom as in a real defocus, and tone-mapped
afterwards. Written: a three-panel PNG (input, radius map from black = 0 to white =
``--max-radius``, result) to ``out/spatially_varying_blur.png`` and
``docs/images/spatially_varying_blur.png``. Printed: the median time of the per-pixel-radius
``box_filter``, of a fixed-radius one and of the table alone.

Example::

    python examples/spatially_varying_blur.py                      # the shipped courtyard map
    python examples/spatially_varying_blur.py --mode radial --max-radius 20
    python examples/spatially_varying_blur.py --input pattern --width 1024 --height 768
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
from importlib.resources import files
from pathlib import Path

import torch
from torch import Tensor

import torchsat
from torchsat import io as tio

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_INPUT = files("torchsat") / "data" / "courtyard.exr"  # shipped with the package (CC0)


def test_pattern(height: int, width: int) -> Tensor:
    """Return a colourful linear-light test pattern ``(3, height, width)`` in [0, 1].

    Checkerboard tinted by a hue ramp, a Siemens star in the middle, a grid of thin lines and rows
    of text-like bars: features at every scale, so every blur radius shows.
    """
    y = torch.arange(height, dtype=torch.float64).view(-1, 1) + 0.5
    x = torch.arange(width, dtype=torch.float64).view(1, -1) + 0.5
    cell = max(4, min(height, width) // 16)
    checker = ((torch.div(x, cell, rounding_mode="floor") + torch.div(y, cell, rounding_mode="floor")) % 2).double()
    hue = 2 * math.pi * x / width
    tint = torch.stack([0.5 + 0.5 * torch.cos(hue - k * 2 * math.pi / 3) for k in range(3)]).expand(3, height, width)
    image = (0.15 + 0.85 * checker) * (0.3 + 0.7 * tint)

    # Siemens star of 24 spokes, radius 0.3 * min(H, W).
    dy, dx = y - height / 2, x - width / 2
    dist = torch.sqrt(dx**2 + dy**2)
    star = (torch.sin(24 * torch.atan2(dy, dx)) > 0).double()
    inside = dist < 0.3 * min(height, width)
    image = torch.where(inside, star.expand(3, height, width) * 0.95 + 0.02, image)

    # Thin grid lines every 2 cells and text-like bars along the top and bottom margins.
    lines = ((x % (2 * cell)) < 1) | ((y % (2 * cell)) < 1)
    image = torch.where(lines & ~inside, torch.ones_like(image), image)
    g = torch.Generator().manual_seed(1)
    bar_h = max(1, cell // 4)
    for row in (cell // 2, height - cell // 2 - bar_h):
        col = cell // 2
        while col < width - cell:
            length = int(torch.randint(2, max(3, cell), (1,), generator=g))
            image[:, row : row + bar_h, col : col + length] = 0.0
            col += length + max(1, cell // 6)
    return image.float()


def radius_map(height: int, width: int, mode: str, max_radius: float, focus: float) -> Tensor:
    """Return the per-pixel box radius ``(height, width)`` in pixels for ``mode`` (``dof``/``radial``)."""
    y = (torch.arange(height, dtype=torch.float32).view(-1, 1) + 0.5) / height
    x = (torch.arange(width, dtype=torch.float32).view(1, -1) + 0.5) / width
    if mode == "dof":
        far = max(focus, 1 - focus)
        r = (y - focus).abs() / far
        return (max_radius * r).expand(height, width).contiguous()
    if mode == "radial":
        d2 = ((x - 0.5) * width) ** 2 + ((y - 0.5) * height) ** 2
        return max_radius * d2 / d2.max()
    raise ValueError(f"mode: expected 'dof' or 'radial', got {mode!r}")


def figure_panels(image: Tensor, radius: Tensor, blurred: Tensor, args: argparse.Namespace) -> Tensor:
    """Display-encoded ``(3, H, 3 W + 2 gap)`` figure: input, radius map (grey, linear), result."""
    operator = args.tonemap
    if operator == "auto":
        operator = "reinhard" if float(image.max()) > 1 else "clamp"
    height, width = radius.shape
    gap = max(2, width // 100)
    spacer = torch.ones(3, height, gap)
    grey = (radius / max(args.max_radius, 1e-12)).clamp(0, 1).expand(3, height, width)
    shown = [tio.tonemap(x, exposure=args.exposure, operator=operator) for x in (image, blurred)]
    return torch.cat([shown[0], spacer, grey, spacer, shown[1]], dim=-1)


def write_png(path: Path, display: Tensor) -> None:
    """Write a display-encoded ``(3, H, W)`` figure as an 8-bit PNG (torchsat.io, OpenImageIO)."""
    # write_image sRGB-encodes linear values; hand it the linear values of the display encoding.
    tio.write_image(path, tio.srgb_decode(display), operator="clamp")


def time_ms(fn, repeat: int) -> float:  # noqa: ANN001 - any callable
    """Median wall time of ``fn()`` in milliseconds over ``repeat`` runs after one warm-up."""
    fn()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(1e3 * (time.perf_counter() - t0))
    return statistics.median(times)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    parser.add_argument(
        "--input",
        default=str(DEFAULT_INPUT),
        help="image to blur (any format OpenImageIO reads), or 'pattern' for the procedural test pattern",
    )
    parser.add_argument("--width", type=int, default=768, help="test pattern width")
    parser.add_argument("--height", type=int, default=512, help="test pattern height")
    parser.add_argument("--mode", choices=("dof", "radial"), default="dof", help="radius map")
    parser.add_argument("--max-radius", type=float, default=12.0, help="largest box radius in pixels")
    parser.add_argument("--focus", type=float, default=0.45, help="sharp row (fraction of height), dof")
    parser.add_argument(
        "--border",
        choices=("zeros", "normalize", "replicate", "reflect", "symmetric", "circular"),
        default="normalize",
        help="box_filter border mode",
    )
    parser.add_argument("--exposure", type=float, default=0.0, help="exposure in stops before tone mapping")
    parser.add_argument(
        "--tonemap",
        choices=("auto", "reinhard", "aces", "clamp"),
        default="auto",
        help="torchsat.io.tonemap operator; auto: reinhard for HDR input, clamp otherwise",
    )
    parser.add_argument("--repeat", type=int, default=5, help="timed runs (median reported)")
    parser.add_argument("--out", type=Path, default=ROOT / "out" / "spatially_varying_blur.png", help="output PNG")
    parser.add_argument(
        "--docs",
        type=str,
        default=str(ROOT / "docs" / "images" / "spatially_varying_blur.png"),
        help="second copy for the README; '' to skip",
    )
    args = parser.parse_args(argv)
    if args.width < 2 or args.height < 2 or args.max_radius < 0 or args.repeat < 1:
        parser.error("--width/--height must be >= 2, --max-radius >= 0 and --repeat >= 1")
    if not 0 <= args.focus <= 1:
        parser.error(f"--focus must lie in [0, 1], got {args.focus}")
    return args


def main(argv: list[str] | None = None) -> dict[str, float]:
    """Run the example; return the measured timings in milliseconds."""
    args = parse_args(argv)
    if args.input == "pattern":
        image = test_pattern(args.height, args.width)
    else:
        image = tio.read_image(args.input)[:3]
    if image.shape[0] == 1:
        image = image.expand(3, -1, -1)
    _, height, width = image.shape
    radius = radius_map(height, width, args.mode, args.max_radius, args.focus)
    batch = image.unsqueeze(0)  # (1, 3, H, W); the (H, W) radius map broadcasts over channels

    blurred = torchsat.box_filter(batch, radius, border=args.border)[0]
    ms_varying = time_ms(lambda: torchsat.box_filter(batch, radius, border=args.border), args.repeat)
    ms_fixed = time_ms(lambda: torchsat.box_filter(batch, args.max_radius, border=args.border), args.repeat)
    ms_sat = time_ms(lambda: torchsat.sat(batch), args.repeat)

    figure = figure_panels(image, radius, blurred, args)
    written = [args.out] + ([Path(args.docs)] if args.docs else [])
    for path in written:
        write_png(path, figure)

    mpix = height * width / 1e6
    source = "test pattern" if args.input == "pattern" else args.input
    print(f"image {width} x {height} x 3 float32 ({source})")
    print(f"radius map '{args.mode}' in [0, {args.max_radius:g}] px, border '{args.border}'")
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, median of {args.repeat} runs:")
    print(f"  box_filter, per-pixel radius : {ms_varying:8.2f} ms ({ms_varying / mpix:.2f} ms/Mpixel)")
    print(f"  box_filter, fixed r = {args.max_radius:<6g} : {ms_fixed:8.2f} ms")
    print(f"  sat (the table alone)        : {ms_sat:8.2f} ms")
    print("wrote " + ", ".join(str(p) for p in written))
    return {"box_filter_varying_ms": ms_varying, "box_filter_fixed_ms": ms_fixed, "sat_ms": ms_sat}


if __name__ == "__main__":
    main()
