"""Precision of box means from summed-area tables: torchsat.box_filter table options vs an exact reference.

For square images of 512² to 4096² and box sides from 1×1 to the whole image, it measures the
max and RMS absolute error of ``torchsat.box_filter(x, radius)`` (float32 input and output,
``border="normalize"``, box side ``b`` odd, ``radius = b / 2``) for

- ``float32 table``: ``table_dtype=torch.float32`` (a plain float32 SAT, as on a GPU in 2005);
- ``float32, offset 0.5``: ``table_dtype=torch.float32, value_offset=0.5`` (the paper's remedy: store
  ``x - 0.5`` so that the table stays small and signed, add 0.5 back after);
- ``float32, mean offset``: ``table_dtype=torch.float32, value_offset="mean"`` (subtract each plane's mean);
- ``float64 table``: ``table_dtype=torch.float64``;
- ``default``: no options (what a user gets).

Images: uniform noise in [0, 1); a smooth diagonal ramp 0.1 + 0.8·(x + y) / (2S) (not a
dyadic fraction, so it uses the whole float32 mantissa); constant plus noise
(0.75 + 0.01·N(0, 1), clipped to [0, 1]); a real HDR environment map (its Rec. 709 luminance,
resized bilinearly to the size; values above 1) and the same divided by its maximum (a real
image in [0, 1]).

Reference (exact box sums, no cumulative float rounding): every input is first rounded to
float32 and then to a multiple of 2⁻²⁴ (values below 0.5 move by at most 3e-8; float32 values of
magnitude 0.5 and above already are such multiples), and torchsat gets exactly these float32
values. Then ``x · 2²⁴`` is an integer, the box sums are exact in an int64 summed-area table
(integer arithmetic: no rounding at any size), and the reference mean is ``sum · 2⁻²⁴ / area``
in float64 (at most two roundings, relative error ~2e-16). The box ∩ image and its
area are computed exactly as torchsat's "normalize" border defines them. A cross-check against
``scipy.ndimage.uniform_filter`` in float64 is printed.

A report, never a test. Target (issue 3): the default float32 ``box_filter`` has max absolute
error ≤ 1e-6 on [0, 1] images up to 4096², for every box size, 1×1 included.

``--generic`` measures the same through ``torch.ops.torchsat._box_filter_generic``, the
device-generic operator that CUDA, MPS and XPU run (timed on the CPU).

Example:
    .venv/bin/python benchmarks/precision.py --json out.json --plot docs/images/precision.png
    .venv/bin/python benchmarks/precision.py --generic --sizes 512 1024 2048
    .venv/bin/python benchmarks/precision.py --quick
"""

from __future__ import annotations

import argparse
import datetime as dt
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from _common import machine_info, machine_summary, plot_lines, print_table, progress, write_json

try:
    import torchsat
except Exception as exc:  # noqa: BLE001 - report that torchsat is missing
    torchsat = None
    TORCHSAT_ERROR = f"{type(exc).__name__}: {exc}"
else:
    TORCHSAT_ERROR = ""

ROOT = Path(__file__).resolve().parents[1]
QUANTUM = 2.0**-24
SIZES = [512, 1024, 2048, 4096]
QUICK_SIZES = [256, 512]
BOX_SIDES = [1, 3, 7, 15, 63, 255, 1023, 4095]
QUICK_BOX_SIDES = [1, 3, 15, 63]
METHODS: dict[str, dict[str, Any]] = {
    "float32 table": {"table_dtype": torch.float32},
    "float32, offset 0.5": {"table_dtype": torch.float32, "value_offset": 0.5},
    "float32, mean offset": {"table_dtype": torch.float32, "value_offset": "mean"},
    "float64 table": {"table_dtype": torch.float64},
    "default": {},
}


def quantize(x: torch.Tensor) -> torch.Tensor:
    """Round to float32, then to the nearest multiple of 2⁻²⁴ (which float32 represents exactly).

    Float32 values of magnitude >= 0.5 are already multiples of 2⁻²⁴ and stay unchanged;
    smaller ones have at most 23 significant bits after rounding, so they are float32 values.

    Args:
        x: float tensor.

    Returns:
        float32 tensor whose values times 2²⁴ are integers.

    Example:
        >>> q = quantize(torch.tensor([0.1, 1.0 / 3.0]))
        >>> bool(((q.double() / 2**-24) % 1 == 0).all())
        True
    """
    q = torch.round(x.float().double() / QUANTUM) * QUANTUM
    out = q.float()
    if not torch.equal(out.double(), q):  # cannot happen for finite float32; guards the reference
        raise ValueError("x: values could not be quantised exactly to float32 multiples of 2**-24")
    return out


def find_hdr(path: str | None) -> Path | None:
    """Return the HDR image to use: ``path``, else torchsat/data/*.exr, else the shared studio.exr.

    Args:
        path: explicit file, or ``None``.

    Returns:
        The path, or ``None`` when none exists.
    """
    if path:
        return Path(path)
    shipped = sorted((ROOT / "torchsat" / "data").glob("*.exr"))
    if shipped:
        return shipped[0]
    shared = ROOT.parent / "shared" / "data" / "hdri" / "studio.exr"
    return shared if shared.exists() else None


def read_exr(path: Path) -> torch.Tensor:
    """Read an EXR with OpenImageIO as a ``(C, H, W)`` float32 tensor (first 3 channels).

    Args:
        path: image file.

    Returns:
        The image.

    Raises:
        RuntimeError: if OpenImageIO cannot open the file.
    """
    import OpenImageIO as oiio

    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise RuntimeError(f"path: OpenImageIO cannot open {path}: {oiio.geterror()}")
    try:
        arr = inp.read_image(format=oiio.FLOAT)
    finally:
        inp.close()
    t = torch.from_numpy(arr.copy())
    if t.ndim == 2:
        t = t[..., None]
    return t[..., :3].permute(2, 0, 1).contiguous()


def make_images(size: int, hdr: torch.Tensor | None, seed: int = 0) -> dict[str, torch.Tensor]:
    """Return the test images at ``size``² as ``(1, C, size, size)`` quantised float32 tensors.

    Args:
        size: side length.
        hdr: ``(3, H, W)`` HDR image (its luminance is resized), or ``None`` to skip the HDR images.
        seed: generator seed.

    Returns:
        Image name -> tensor.

    Example:
        >>> sorted(make_images(8, None))
        ['constant+noise', 'ramp', 'uniform noise']
    """
    g = torch.Generator().manual_seed(seed)
    yy, xx = torch.meshgrid(
        torch.arange(size, dtype=torch.float64), torch.arange(size, dtype=torch.float64), indexing="ij"
    )
    images = {
        "uniform noise": torch.rand(1, 1, size, size, generator=g),
        "ramp": (0.1 + 0.8 * (xx + yy) / (2 * size))[None, None],
        "constant+noise": (0.75 + 0.01 * torch.randn(1, 1, size, size, generator=g, dtype=torch.float64)).clamp(0, 1),
    }
    if hdr is not None:
        lum = (torch.tensor([0.2126, 0.7152, 0.0722], dtype=torch.float64)[:, None, None] * hdr.double()).sum(0)
        big = F.interpolate(lum[None, None], size=(size, size), mode="bilinear", align_corners=False)
        images["HDR"] = big
        images["HDR ÷ max"] = big / big.max()
    return {k: quantize(v) for k, v in images.items()}


def exact_table(x: torch.Tensor) -> torch.Tensor:
    """Return the padded int64 summed-area table of ``x · 2²⁴`` (exact).

    Args:
        x: ``(..., H, W)`` float32, values multiples of 2⁻²⁴.

    Returns:
        ``(..., H+1, W+1)`` int64.

    Example:
        >>> exact_table(torch.full((1, 2), 2.0**-24)).tolist()
        [[0, 0, 0], [0, 1, 2]]
    """
    n = torch.round(x.double() / QUANTUM).long()  # exact integers
    return F.pad(n.cumsum(-1).cumsum(-2), (1, 0, 1, 0))


def reference_box_means(x: torch.Tensor, side: int, table: torch.Tensor | None = None) -> torch.Tensor:
    """Exact box means over box ∩ image for odd box side ``side`` ("normalize" border).

    Args:
        x: ``(N, C, H, W)`` float32, values multiples of 2⁻²⁴.
        side: odd box side (radius ``side / 2`` around each pixel centre).
        table: :func:`exact_table` of ``x`` when already computed.

    Returns:
        float64 means, ``(N, C, H, W)``.

    Example:
        >>> x = quantize(torch.rand(1, 1, 5, 6))
        >>> ref = reference_box_means(x, 3)
        >>> exp = F.avg_pool2d(x.double(), 3, stride=1, padding=1, count_include_pad=False)
        >>> bool(torch.allclose(ref, exp, rtol=0, atol=1e-15))
        True
    """
    if side % 2 != 1:
        raise ValueError(f"side: expected an odd box side, got {side}")
    h, w = x.shape[-2:]
    table = exact_table(x) if table is None else table
    k = side // 2
    iy, ix = torch.arange(h), torch.arange(w)
    y0, y1 = (iy - k).clamp(0, h), (iy + k + 1).clamp(0, h)
    x0, x1 = (ix - k).clamp(0, w), (ix + k + 1).clamp(0, w)
    # Row-box sums first (along x), then along y: table[y1, x1] - table[y1, x0] - ...
    cols = _shifted(table, k + 1, -1, w) - _shifted(table, -k, -1, w)  # (..., H+1, W)
    sums = _shifted(cols, k + 1, -2, h) - _shifted(cols, -k, -2, h)  # (..., H, W)
    area = ((y1 - y0)[:, None] * (x1 - x0)[None, :]).double()
    return sums.double() * QUANTUM / area


def _shifted(t: torch.Tensor, offset: int, dim: int, n: int) -> torch.Tensor:
    """``t.index_select(dim, (arange(n) + offset).clamp(0, L - 1))`` with slices (L = t.size(dim))."""
    last = t.size(dim) - 1
    lo = min(n, max(0, -offset))  # leading indices clamped to 0
    start = max(0, offset)
    stop = min(n + offset, last + 1)  # exclusive end of the unclamped run
    mid = max(0, stop - start) if lo < n else 0
    hi = n - lo - mid  # trailing indices clamped to L - 1
    parts = []
    if lo:
        parts.append(t.narrow(dim, 0, 1).expand(*[lo if d == dim % t.ndim else -1 for d in range(t.ndim)]))
    if mid:
        parts.append(t.narrow(dim, start, mid))
    if hi:
        parts.append(t.narrow(dim, last, 1).expand(*[hi if d == dim % t.ndim else -1 for d in range(t.ndim)]))
    return torch.cat(parts, dim)


def cross_check(seed: int = 1) -> list[list[Any]]:
    """Compare the exact reference with ``scipy.ndimage.uniform_filter`` in float64.

    Args:
        seed: generator seed.

    Returns:
        Table rows ``[check, max abs difference]``.
    """
    try:
        import scipy.ndimage as ndimage
    except ImportError:
        return [["scipy cross-check", "scipy not installed"]]
    g = torch.Generator().manual_seed(seed)
    x = quantize(torch.rand(1, 1, 256, 256, generator=g))
    x64 = x[0, 0].double().numpy()
    rows: list[list[Any]] = []
    for side in (1, 15, 101, 513):
        num = ndimage.uniform_filter(x64, side, mode="constant", cval=0.0)
        den = ndimage.uniform_filter(x64 * 0 + 1, side, mode="constant", cval=0.0)
        sp = torch.from_numpy(num / den)
        diff = (reference_box_means(x, side)[0, 0] - sp).abs().max().item()
        rows.append([f"exact reference vs scipy uniform_filter float64, 256², box {side}", diff])
    return rows


def generic_box_filter(x: torch.Tensor, radius: float, table_dtype=None, offset=None) -> torch.Tensor:
    """``torchsat.box_filter`` through the device-generic operator (the CUDA/MPS/XPU path) on the CPU."""
    r = torch.tensor(float(radius), dtype=torch.float64)
    if offset == "mean":
        x64 = x.to(torch.float64)
        offset = torch.where(torch.isfinite(x64), x64, 0.0).mean(dim=(-2, -1), keepdim=True)
    elif offset is not None:
        offset = torch.tensor(float(offset), dtype=torch.float64)
    return torch.ops.torchsat._box_filter_generic(x, r, r, "normalize", table_dtype, offset)


def measure(
    sizes: list[int], sides: list[int], hdr: torch.Tensor | None, generic: bool = False
) -> list[dict[str, Any]]:
    """Measure every (image, size, box side, method) error.

    Args:
        sizes: image sides.
        sides: odd box sides below the image size; the whole image (side 2S+1) is always added.
        hdr: HDR image or ``None``.
        generic: measure the device-generic operator (``torch.ops.torchsat._box_filter_generic``,
            what CUDA, MPS and XPU run) instead of the native CPU kernel.

    Returns:
        One dict per measurement with ``max_abs`` and ``rms`` (``None`` where the call failed,
        with ``error``).
    """
    rows: list[dict[str, Any]] = []
    work = [(s, b) for s in sizes for b in [b for b in sides if b < s] + [2 * s + 1]]
    fns: dict[str, Callable[[torch.Tensor, float], torch.Tensor]] = {
        name: (lambda x, r, kw=kw: torchsat.box_filter(x, r, border="normalize", **kw)) for name, kw in METHODS.items()
    }
    if generic:
        fns = {name: (lambda x, r, kw=kw: generic_box_filter(x, r, **kw)) for name, kw in METHODS.items()}
    last_size = None
    images: dict[str, torch.Tensor] = {}
    tables: dict[str, torch.Tensor] = {}
    for size, side in progress(work, desc="precision"):
        if size != last_size:
            images, last_size = make_images(size, hdr), size
            tables = {k: exact_table(v) for k, v in images.items()}
        for img_name, x in images.items():
            ref = reference_box_means(x, side, tables[img_name])
            for name, fn in fns.items():
                row: dict[str, Any] = {
                    "image": img_name,
                    "size": size,
                    "box": side,
                    "box_label": "whole" if side > size else f"{side}×{side}",
                    "method": name,
                    "max_abs": None,
                    "rms": None,
                }
                try:
                    out = fn(x, side / 2)
                    err = out.double() - ref
                    row["max_abs"] = err.abs().max().item()
                    row["rms"] = err.pow(2).mean().sqrt().item()
                    row["out_dtype"] = str(out.dtype).replace("torch.", "")
                except Exception as exc:  # noqa: BLE001 - a failing option is reported, not fatal
                    row["error"] = f"{type(exc).__name__}: {str(exc).splitlines()[0][:120]}"
                rows.append(row)
            del ref
    return rows


def _get(rows: list[dict[str, Any]], **key: Any) -> list[dict[str, Any]]:
    return [r for r in rows if all(r[k] == v for k, v in key.items())]


def report(data: dict[str, Any]) -> list[dict[str, Any]]:
    """Print the full table, the worst case per image and method, and the target.

    Args:
        data: collected results.

    Returns:
        Target rows.
    """
    rows = data["results"]
    print(f"# precision — {data['started']}\n")
    print(machine_summary(data["machine"]))
    if data["torchsat_error"]:
        print(f"torchsat import failed: {data['torchsat_error']}")
    print(f"HDR image: {data['hdr']}\n")
    print_table(["check", "max abs diff"], data["checks"], title="Reference cross-check")
    names = list(METHODS)

    def cell(r: dict[str, Any] | None, key: str) -> Any:
        if r is None:
            return None
        return r.get("error", "error")[:40] if r[key] is None else r[key]

    keys = list(dict.fromkeys((r["image"], r["size"], r["box"], r["box_label"]) for r in rows))
    full = []
    for img, size, box, label in keys:
        sel = {r["method"]: r for r in _get(rows, image=img, size=size, box=box)}
        full.append(
            [img, f"{size}²", label]
            + [cell(sel.get(m), "max_abs") for m in names]
            + [cell(sel.get(m), "rms") for m in names]
        )
    print_table(
        ["image", "size", "box"] + [f"max: {m}" for m in names] + [f"rms: {m}" for m in names],
        full,
        title="Absolute error of box means against the exact reference",
    )

    worst = []
    for img in dict.fromkeys(r["image"] for r in rows):
        for size in dict.fromkeys(r["size"] for r in rows):
            line: list[Any] = [img, f"{size}²"]
            for m in names:
                vals = [r["max_abs"] for r in _get(rows, image=img, size=size, method=m) if r["max_abs"] is not None]
                line.append(max(vals) if vals else None)
            worst.append(line)
    print_table(["image", "size"] + names, worst, title="Worst max absolute error over all box sizes")

    targets = []
    unit = [r for r in rows if r["method"] == "default" and r["image"] != "HDR"]
    vals = [r["max_abs"] for r in unit if r["max_abs"] is not None]
    failed = [r for r in unit if r["max_abs"] is None]
    worst_default = max(vals) if vals else None
    met = None if worst_default is None or failed else worst_default <= 1e-6
    targets.append(
        {
            "target": f"default box_filter, [0, 1] images up to {max(r['size'] for r in rows)}², "
            "every box: max abs err ≤ 1e-6",
            "measured": worst_default,
            "met": met,
        }
    )
    print_table(
        ["target (issue 3 item 6)", "measured", "met"],
        [[t["target"], t["measured"], {True: "yes", False: "NO", None: "—"}[t["met"]]] for t in targets],
        title="Target",
    )
    return targets


def plot(data: dict[str, Any], path: str) -> None:
    """Save max-error-vs-box-side curves, one panel per image at the largest size.

    Errors of exactly 0 are drawn at 1e-12 so that they show on the log axis.

    Args:
        data: collected results.
        path: PNG file.
    """
    rows = data["results"]
    size = max(r["size"] for r in rows)
    panels = {}
    for img in dict.fromkeys(r["image"] for r in rows):
        lines = {}
        for m in METHODS:
            sel = [r for r in _get(rows, image=img, size=size, method=m) if r["max_abs"] is not None]
            if sel:
                lines[m] = ([min(r["box"], 2 * size) for r in sel], [max(r["max_abs"], 1e-12) for r in sel])
        panels[f"{img}, {size}² (rightmost point: whole image)"] = lines
    noise = {}
    for m in METHODS:
        sel = [r for r in _get(rows, image="uniform noise", box=1, method=m) if r["max_abs"] is not None]
        if sel:
            noise[m] = ([r["size"] for r in sel], [max(r["max_abs"], 1e-12) for r in sel])
    panels["uniform noise, 1×1 box, vs image side"] = noise
    plot_lines(
        path,
        panels,
        xlabel="box side [px] (last panel: image side)",
        ylabel="max abs error (0 drawn at 1e-12)",
        ncols=3,
        suptitle="torchsat.box_filter on float32 images: max error of box means vs exact reference",
        styles={"default": {"linestyle": "--", "marker": "x", "markersize": 6}},
        hlines={"target 1e-6": 1e-6},
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="256² and 512², 5 box sizes (a smoke run)")
    parser.add_argument("--sizes", type=int, nargs="+", default=None, help="image sides (default 512 1024 2048 4096)")
    parser.add_argument("--hdr", default=None, help="EXR image (default: torchsat/data/*.exr)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--json", metavar="PATH", help="write the results as JSON")
    parser.add_argument("--plot", metavar="PATH", help="write a PNG plot")
    parser.add_argument(
        "--generic", action="store_true", help="measure the device-generic operator (the CUDA/MPS/XPU path)"
    )
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    if torchsat is None or not hasattr(torchsat, "box_filter"):
        print(f"torchsat.box_filter is not available ({TORCHSAT_ERROR or 'attribute missing'})", file=sys.stderr)
        return 1
    sizes = args.sizes or (QUICK_SIZES if args.quick else SIZES)
    sides = QUICK_BOX_SIDES if args.quick else BOX_SIDES
    hdr_path = find_hdr(args.hdr)
    hdr = read_exr(hdr_path) if hdr_path is not None else None
    data: dict[str, Any] = {
        "benchmark": "precision",
        "started": dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "machine": machine_info(),
        "torchsat_error": TORCHSAT_ERROR,
        "hdr": None if hdr_path is None else f"{hdr_path} ({tuple(hdr.shape)}, max {hdr.max().item():.4g})",
        "settings": {
            "sizes": sizes,
            "box_sides": sides,
            "quick": args.quick,
            "reference": "exact int64 SAT",
            "path": "generic (torch.ops.torchsat._box_filter_generic, on the CPU)" if args.generic else "native",
        },
        "checks": cross_check(),
    }
    data["results"] = measure(sizes, sides, hdr, args.generic)
    data["targets"] = report(data)
    if args.json:
        print(f"wrote {write_json(args.json, data)}")
    if args.plot:
        plot(data, args.plot)
        print(f"wrote {args.plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
