"""The radius sweep of ``bench_box_filter.py --radius-sweep``: time per pixel against the box size.

A summed-area table promises a box of any size for the same four reads; this sweep shows where
torchsat keeps that promise. For each ``r_max`` (1 to 1024 and a radius wider than the image,
around every route boundary: 128 / 129), on a ``(1, 3, S, S)`` float32 image:

- ``per-pixel``: a ``(1, 1, S, S)`` radius map uniform in ``[0, r_max]`` (the route for radius
  maps), forward and forward+backward (gradients for the image and the map);
- ``fixed``: the one radius ``r_max + 0.5`` (the ``(2 r_max + 1)²`` box), forward and
  forward+backward (image gradient), beside ``cv2.boxFilter`` with the same box (OpenCV has no
  autograd; boxes wider than the image are not timed for it).

torchsat is timed at every SIMD level asked for; the peer once. The report gives nanoseconds per
pixel (per image pixel, all three channels) and each time over the time at ``r_max = 31``.
"""

from __future__ import annotations

from typing import Any

import torch
from _common import format_time, print_table, simd, time_fn

try:
    import cv2
except ImportError:  # pragma: no cover - the peer is optional
    cv2 = None

import torchsat


def radii(size: int, quick: bool) -> list[int]:
    """The ``r_max`` of the sweep: the route boundary 128/129 and one radius wider than the image."""
    base = [1, 4, 31, 128, 129, 256] if quick else [1, 4, 16, 31, 64, 128, 129, 256, 1024]
    return [r for r in base if r < size] + [int(1.5 * size)]


def _cases(size: int, rmax: int, gen: torch.Generator) -> dict[str, Any]:
    x = torch.rand(1, 3, size, size, generator=gen)
    return {
        "x": x,
        "g": torch.randn(1, 3, size, size, generator=gen),
        "map": torch.rand(1, 1, size, size, generator=gen) * rmax,
        "hwc": x[0].permute(1, 2, 0).contiguous().numpy(),
    }


def _torchsat_fns(inp: dict[str, Any], rmax: int) -> dict[tuple[str, str], Any]:
    x, g, rmap = inp["x"], inp["g"], inp["map"]

    def fwd(radius: Any) -> Any:
        def run() -> None:
            with torch.no_grad():
                torchsat.box_filter(x, radius)

        return run

    def fwd_bwd(radius: Any) -> Any:
        xr = x.clone().requires_grad_(True)
        rr = radius.clone().requires_grad_(True) if isinstance(radius, torch.Tensor) else radius

        def run() -> None:
            xr.grad = None
            if isinstance(rr, torch.Tensor):
                rr.grad = None
            torchsat.box_filter(xr, rr).backward(g)

        return run

    fixed = rmax + 0.5
    return {
        ("per-pixel", "forward"): fwd(rmap),
        ("per-pixel", "forward+backward"): fwd_bwd(rmap),
        ("fixed", "forward"): fwd(fixed),
        ("fixed", "forward+backward"): fwd_bwd(fixed),
    }


def run_sweep(size: int, levels: list[str | None], *, quick: bool, warmup: int, repeats: int,
              budget: float) -> tuple[list[dict[str, Any]], dict[str, list[dict[str, Any]]]]:
    """Time the sweep: the peer's records and, per SIMD level, torchsat's (``bench_*`` JSON layout)."""
    gen = torch.Generator().manual_seed(0)
    peers: list[dict[str, Any]] = []
    per_level: dict[str, list[dict[str, Any]]] = {str(lvl): [] for lvl in levels}
    for rmax in radii(size, quick):
        inp = _cases(size, rmax, gen)
        case = f"r_max={rmax}"
        if cv2 is not None and 2 * rmax + 1 <= size:
            k = 2 * rmax + 1
            t = time_fn(lambda hwc=inp["hwc"], k=k: cv2.boxFilter(hwc, -1, (k, k)), warmup=warmup, repeats=repeats,
                        max_total_s=budget)
            peers.append({"case": case, "size": size, "method": "cv2 fixed", "mode": "forward",
                          "timing": t.as_dict()})
        for lvl in levels:
            with simd(lvl):
                for (kind, mode), fn in _torchsat_fns(inp, rmax).items():
                    t = time_fn(fn, warmup=warmup, repeats=repeats, max_total_s=budget)
                    per_level[str(lvl)].append({"case": case, "size": size, "method": f"torchsat {kind}",
                                                "mode": mode, "timing": t.as_dict(), "simd": lvl})
    return peers, per_level


def report_sweep(peers: list[dict[str, Any]], per_level: dict[str, list[dict[str, Any]]], size: int) -> None:
    """Print ns per pixel and the ratio to ``r_max = 31`` per level."""
    px = size * size
    cv = {r["case"]: r["timing"]["median_s"] for r in peers}
    for lvl, rows in per_level.items():
        med = {(r["case"], r["method"], r["mode"]): r["timing"]["median_s"] for r in rows}
        cases = list(dict.fromkeys(r["case"] for r in rows))
        cols = [("torchsat per-pixel", "forward"), ("torchsat per-pixel", "forward+backward"),
                ("torchsat fixed", "forward"), ("torchsat fixed", "forward+backward")]
        table = []
        for case in cases:
            row: list[Any] = [case]
            for m, mode in cols:
                t = med.get((case, m, mode))
                ref = med.get(("r_max=31", m, mode))
                row += [f"{t / px * 1e9:.1f}" if t else "", f"{t / ref:.2f}" if t and ref else ""]
            c = cv.get(case)
            f = med.get((case, "torchsat fixed", "forward"))
            row += [format_time(c) if c else "", f"{f / c:.2f}" if c and f else ""]
            table.append(row)
        heads = ["r_max"]
        for m, mode in cols:
            short = f"{m.split()[1]} {'fwd' if mode == 'forward' else 'fwd+bwd'}"
            heads += [f"{short} ns/px", f"{short} / r=31"]
        heads += ["cv2 fixed fwd", "fixed fwd / cv2"]
        print_table(heads, table, title=f"Radius sweep at SIMD level {lvl}: {size}²×3 float32, time per pixel")
