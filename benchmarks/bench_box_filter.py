"""Benchmark box filtering: torchsat.box_filter against fixed-size box filters and a hand-written SAT.

Input: a 2048×2048×3 float32 image (``(1, 3, 2048, 2048)`` for torch, HWC for OpenCV, CHW for
scipy), uniform in [0, 1). Three cases:

- ``r=7`` and ``r=31``: a fixed (2r+1)² box. torchsat gets ``radius=r + 0.5`` (its radius is the
  half width in pixels measured from the pixel centre, so r + 0.5 is the (2r+1) box); the peers
  get ``ksize=2r+1``.
- ``per-pixel r∈[0,31]``: every pixel has its own fractional radius (a ``(1, 1, H, W)`` map drawn
  uniformly from [0, 31]); only torchsat and the hand-written cumsum+gather version can do this.

Peers (each with its own default border; timing does not depend on it materially):
``cv2.boxFilter`` (normalize=True, HWC, BORDER_REFLECT_101), ``kornia.filters.box_blur``
(separable, reflect), ``F.avg_pool2d`` (stride 1, padding r, count_include_pad=False, i.e. the
same "normalize" border as torchsat's default), ``scipy.ndimage.uniform_filter`` (CHW,
size (1, k, k), reflect) and :func:`box_filter_cumsum_gather`, the cumsum + gather code a user
writes by hand for fractional per-pixel boxes. OpenCV and scipy have no autograd, so they
appear in the forward columns only. ``torchsat, image table`` (per-pixel case) is the same call
forced onto the image-sized float64 table (``torchsat._C.set_local_tables(False)``), the path
per-pixel radii took before the strip-local tables.

Forward+backward: ``out.backward(g)`` with a fixed random ``g``, gradients for the image (and
for the radius map in the per-pixel case).

Peak memory: each case runs once in a fresh subprocess. After imports, a small
warm-up call and the allocation of the inputs, the child resets the kernel's peak-RSS counter
(writes ``5`` to ``/proc/self/clear_refs``), runs forward, reads ``VmHWM`` from
``/proc/self/status``, runs backward and reads it again. "Peak extra" is ``VmHWM`` minus the
RSS just before the forward: every byte the call made resident (outputs, saved tensors,
gradients, temporaries, whichever allocator they came from), not counting the inputs. Where
``clear_refs`` is not writable, it falls back to ``ru_maxrss`` minus the RSS before the call,
which can only under-report (a peak below the child's earlier high-water mark is invisible);
the table's "how" column says which was used.

SIMD levels: the peers (cumsum+gather, OpenCV, kornia, ``avg_pool2d``, scipy) do not depend on
torchsat's SIMD level, so they are timed once per case; the two torchsat rows are then timed once
per level asked for with ``--simd`` (forced with ``torchsat._C.set_simd``), on the same inputs,
and torchsat's checks against the baseline are repeated per level. The memory children run at
one level, the highest measured.

A report, never a test: it prints the baseline checks and the peers' times once, then one block
per SIMD level (its title names the level) with torchsat's checks, its times with ratios
against the peers of the same run and the issue's targets, then, for several levels, a table
comparing them, and the memory table. Every table's caption and the JSON's ``machine`` record
the CPU model, the SIMD levels it supports, the levels used, the thread count and the torch and
torchsat versions. ``avg_pool2d`` at r=31 takes seconds per call: it is timed with one call (and
its forward+backward is skipped with ``--skip-slow``).

Flags:
    --quick: 512²×3 image, 1 warm-up call and 3 timed calls, fewer memory cases (a smoke run).
    --size S: image side (default 2048, 512 with ``--quick``).
    --threads N: thread count (default 2).
    --simd LEVEL|all: torchsat SIMD level to measure (scalar, avx2, avx512f), or ``all`` for
        every level this CPU supports (scalar first); default: the level in use. A level the
        CPU lacks is a usage error naming what it supports.
    --repeats N: max timed calls per method and mode (default 7).
    --max-seconds S: time budget per method and mode (default 3 s).
    --skip-slow: skip ``avg_pool2d`` forward+backward at r=31.
    --no-memory: skip the peak-memory subprocesses.
    --memory-only: measure peak memory only, no timings.
    --radius-sweep: instead of the cases above, time per pixel against the box size, per-pixel
        and fixed radii, forward and forward+backward, r_max from 1 to wider than the image, with
        ``cv2.boxFilter`` at the same fixed sizes (``_radius_sweep.py``).
    --json PATH: write the results as JSON: ``machine`` (:func:`_common.machine_info`),
        ``settings``, ``checks`` (baseline), ``peers`` (timing rows), ``levels`` (level ->
        ``simd``, ``threads``, ``checks``, ``timings``: torchsat's rows, ``targets``) and
        ``memory``.
    --plot PATH: write a PNG bar chart (one bar per peer, one per torchsat method and level).

Example:
    .venv/bin/python benchmarks/bench_box_filter.py --json out.json --plot docs/images/bench_box_filter.png
    .venv/bin/python benchmarks/bench_box_filter.py --quick --simd all
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import sys
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from _box_filter_report import CASES, METHODS, PEERS, TORCHSAT_METHODS, plot, report  # noqa: F401
from _common import (
    add_simd_argument,
    machine_info,
    num_threads,
    print_compare,
    progress,
    resolve_simd,
    simd,
    time_fn,
    write_json,
)
from _peak_memory import peak_extra_kib, run_children

try:
    import cv2
except ImportError:
    cv2 = None
try:
    import kornia
except ImportError:
    kornia = None
try:
    import scipy.ndimage as ndimage
except ImportError:
    ndimage = None
try:
    import torchsat
except Exception as exc:  # noqa: BLE001 - report the peers without torchsat
    torchsat = None
    TORCHSAT_ERROR = f"{type(exc).__name__}: {exc}"
else:
    TORCHSAT_ERROR = ""

R_MAX = 31.0


def box_filter_cumsum_gather(x: torch.Tensor, radius: float | torch.Tensor) -> torch.Tensor:
    """Box-filter every pixel over its own fractional box, the way a user writes it by hand.

    The padded summed-area table ``S`` (``cumsum`` twice, a zero row and column in front) is the
    exact integral of the piecewise-constant image at integer corners; its bilinear
    interpolation (four ``gather`` reads per corner) is the exact integral at real corners. The
    box of radius ``r`` around pixel centre ``(j + 0.5, i + 0.5)`` is clipped to the image and
    divided by its clipped area (torchsat's ``border="normalize"``); where the area is 0
    (``r = 0``) the pixel itself is returned, the limit ``r -> 0``. Differentiable in ``x`` and
    ``radius`` by autograd (floor indices carry no gradient, the interpolation weights do).

    Args:
        x: image ``(N, C, H, W)``, floating point. The table is accumulated in ``x.dtype``.
        radius: half width in pixels, a number or a tensor broadcastable to ``(N, 1, H, W)``
            or ``(N, C, H, W)`` (isotropic: the same radius along x and y), >= 0.

    Returns:
        The filtered image, ``(N, C, H, W)``, dtype of ``x``.

    Shape:
        - x: :math:`(N, C, H, W)`
        - radius: scalar, :math:`(N|1, 1|C, H|1, W|1)`
        - output: :math:`(N, C, H, W)`

    Example:
        >>> x = torch.arange(12.0).reshape(1, 1, 3, 4)
        >>> box_filter_cumsum_gather(x, 0.5).equal(x)
        True
        >>> box_filter_cumsum_gather(x, 100.0)[0, 0, 0, 0].item()
        5.5
    """
    if x.ndim != 4:
        raise ValueError(f"x: expected (N, C, H, W), got shape {tuple(x.shape)}")
    n, c, h, w = x.shape
    r = torch.as_tensor(radius, dtype=x.dtype, device=x.device)
    r = r.reshape((1,) * (4 - r.ndim) + tuple(r.shape)) if r.ndim < 4 else r
    cr = r.shape[1]
    r = r.expand(n, cr, h, w)
    table = F.pad(x.cumsum(-1).cumsum(-2), (1, 0, 1, 0)).flatten(-2)  # (N, C, (H+1)(W+1))
    cx = torch.arange(w, dtype=x.dtype, device=x.device) + 0.5
    cy = (torch.arange(h, dtype=x.dtype, device=x.device) + 0.5)[:, None]
    x0, x1 = (cx - r).clamp(0, w), (cx + r).clamp(0, w)
    y0, y1 = (cy - r).clamp(0, h), (cy + r).clamp(0, h)

    def corner(y: torch.Tensor, xx: torch.Tensor) -> torch.Tensor:
        iy = y.detach().floor().clamp(max=h - 1)
        ix = xx.detach().floor().clamp(max=w - 1)
        fy, fx = y - iy, xx - ix
        idx = (iy.long() * (w + 1) + ix.long()).reshape(n, cr, h * w)

        def at(offset: int) -> torch.Tensor:
            # One index per radius channel, broadcast (a view) over the image channels.
            return table.gather(-1, (idx + offset).expand(n, c, h * w)).view(n, c, h, w)

        top = (1 - fx) * at(0) + fx * at(1)
        bottom = (1 - fx) * at(w + 1) + fx * at(w + 2)
        return (1 - fy) * top + fy * bottom

    box = corner(y1, x1) - corner(y0, x1) - corner(y1, x0) + corner(y0, x0)
    area = (x1 - x0) * (y1 - y0)
    return torch.where(area > 0, box / area.clamp_min(torch.finfo(x.dtype).tiny), x)


def _check_inputs(seed: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Small float64 image ``(2, 3, 37, 53)``, radius map with the kinks 0 and 0.5, output grad."""
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(2, 3, 37, 53, generator=g, dtype=torch.float64)
    # Radii from 0.25 px up: below that the hand-written (table difference) / area loses digits to
    # cancellation (error ~ eps · |S| / area, 1e-11 at r = 0.01 here), which torchsat avoids; the
    # exact values 0 and 0.5 (kinks of the bilinear lookup) are included.
    r = 0.25 + torch.rand(2, 1, 37, 53, generator=g, dtype=torch.float64) * 40
    r[0, 0, :3] = 0.0
    r[1, 0, :3] = 0.5
    return x, r, torch.randn(x.shape, generator=g, dtype=torch.float64)


def check_baseline(seed: int = 0) -> list[list[Any]]:
    """Check the hand-written baseline against direct box sums on small float64 inputs.

    It does not use torchsat, so it runs once (not per SIMD level).

    Args:
        seed: generator seed.

    Returns:
        Table rows ``[check, max abs difference, ok]``.
    """
    x, _, _ = _check_inputs(seed)
    rows: list[list[Any]] = []
    for k in (0, 3, 20, 60):
        ref = F.avg_pool2d(F.pad(x, (k, k, k, k)), 2 * k + 1, stride=1, padding=0, divisor_override=1) / F.avg_pool2d(
            F.pad(torch.ones_like(x), (k, k, k, k)), 2 * k + 1, stride=1, divisor_override=1
        )
        err = (box_filter_cumsum_gather(x, k + 0.5) - ref).abs().max().item()
        rows.append([f"cumsum+gather r={k}.5 vs direct box sums ∩ image (float64)", err, err < 1e-12])
    return rows


def check_torchsat(seed: int = 0) -> list[list[Any]]:
    """Check torchsat against the hand-written baseline on small inputs, at the SIMD level in use.

    Args:
        seed: generator seed.

    Returns:
        Table rows ``[check, max abs difference, ok]``.
    """
    if torchsat is None or not hasattr(torchsat, "box_filter"):
        return [["torchsat vs cumsum+gather", None, "n/a (no torchsat.box_filter)"]]
    x, r, gout = _check_inputs(seed)
    rows: list[list[Any]] = []
    xg, rg = x.clone().requires_grad_(True), r.clone().requires_grad_(True)
    xt, rt = x.clone().requires_grad_(True), r.clone().requires_grad_(True)
    a = box_filter_cumsum_gather(xg, rg)
    b = torchsat.box_filter(xt, rt, border="normalize")
    a.backward(gout)
    b.backward(gout)
    for name, u, v in (
        ("forward", a, b),
        ("grad input", xg.grad, xt.grad),
        ("grad radius", rg.grad, rt.grad),
    ):
        err = (u - v).abs().max().item()
        rows.append(
            [f"torchsat vs cumsum+gather, per-pixel r∈{{0, 0.5, [0.25, 40]}}, {name} (float64)", err, err < 1e-9]
        )
    x32 = x.float()
    for k in (7, 31):
        ref = box_filter_cumsum_gather(x, k + 0.5)
        err = (torchsat.box_filter(x32, k + 0.5).double() - ref).abs().max().item()
        rows.append([f"torchsat float32 r={k}.5 vs float64 baseline", err, err < 1e-6])
    return rows


def make_inputs(size: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Return the image ``(1, 3, S, S)``, a radius map ``(1, 1, S, S)`` in [0, 31] and an output grad.

    Args:
        size: image side S.
        seed: generator seed.

    Returns:
        ``(x, radius, grad_out)``, float32.

    Example:
        >>> x, r, g = make_inputs(8)
        >>> tuple(x.shape), tuple(r.shape), bool(r.max() <= 31)
        ((1, 3, 8, 8), (1, 1, 8, 8), True)
    """
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(1, 3, size, size, generator=g)
    r = torch.rand(1, 1, size, size, generator=g) * R_MAX
    return x, r, torch.randn(1, 3, size, size, generator=g)


def forward_fns(
    case: str, x: torch.Tensor, radius: torch.Tensor
) -> dict[str, Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None]:
    """Return, per method, ``f(x, radius_map) -> output`` for one case (``None``: cannot do it).

    Args:
        case: one of :data:`CASES`.
        x: the image (used for the layouts OpenCV and scipy want).
        radius: the per-pixel radius map.

    Returns:
        Method name -> callable. Non-torch peers return numpy arrays (no autograd).
    """
    fns: dict[str, Callable[[torch.Tensor, torch.Tensor], Any] | None] = dict.fromkeys(METHODS)
    has_ts = torchsat is not None and hasattr(torchsat, "box_filter")
    if case == "per-pixel r∈[0,31]":
        if has_ts:
            # Each call picks its path (the backward pass that follows uses the same one): the
            # default strip-local tables, or the image-sized float64 table they replaced.
            def ts(xx: torch.Tensor, rr: torch.Tensor, local: bool) -> torch.Tensor:
                torchsat._C.set_local_tables(local)
                return torchsat.box_filter(xx, rr)

            fns["torchsat"] = lambda xx, rr: ts(xx, rr, True)
            if hasattr(torchsat._C, "set_local_tables"):
                fns["torchsat, image table"] = lambda xx, rr: ts(xx, rr, False)
        fns["cumsum+gather"] = box_filter_cumsum_gather
        return fns
    k = int(case.split("=")[1])
    ksize = 2 * k + 1
    if has_ts:
        fns["torchsat"] = lambda xx, rr: torchsat.box_filter(xx, k + 0.5)
    fns["cumsum+gather"] = lambda xx, rr: box_filter_cumsum_gather(xx, k + 0.5)
    if cv2 is not None:
        hwc = np.ascontiguousarray(x[0].detach().permute(1, 2, 0).numpy())
        fns["cv2"] = lambda xx, rr: cv2.boxFilter(hwc, -1, (ksize, ksize), normalize=True)
    if kornia is not None:
        fns["kornia"] = lambda xx, rr: kornia.filters.box_blur(xx, (ksize, ksize))
    fns["avg_pool2d"] = lambda xx, rr: F.avg_pool2d(xx, ksize, stride=1, padding=k, count_include_pad=False)
    if ndimage is not None:
        chw = np.ascontiguousarray(x[0].detach().numpy())
        fns["scipy"] = lambda xx, rr: ndimage.uniform_filter(chw, size=(1, ksize, ksize))
    return fns


AUTOGRAD = {"torchsat", "torchsat, image table", "cumsum+gather", "kornia", "avg_pool2d"}


def time_case(
    case: str,
    inputs: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
    methods: list[str],
    *,
    warmup: int,
    repeats: int,
    budget: float,
    skip_slow: bool,
    level: str | None = None,
) -> list[dict[str, Any]]:
    """Time forward and forward+backward of some methods for one case.

    Args:
        case: one of :data:`CASES`.
        inputs: :func:`make_inputs` result ``(x, radius, grad_out)``.
        methods: names from :data:`METHODS` to time.
        warmup: untimed calls.
        repeats: max timed calls.
        budget: seconds per method and mode before stopping the repeats.
        skip_slow: skip avg_pool2d forward+backward at r=31.
        level: the SIMD level in force (recorded as ``simd`` in torchsat's rows).

    Returns:
        One row per (method, mode).
    """
    x, r, gout = inputs
    size = x.shape[-1]
    rows = []
    for method, f in forward_fns(case, x, r).items():
        if method not in methods:
            continue
        for mode in ("forward", "forward+backward"):
            row: dict[str, Any] = {"case": case, "size": size, "method": method, "mode": mode, "timing": None}
            if method in TORCHSAT_METHODS:
                row["simd"] = level
            rows.append(row)
            if f is None or (mode == "forward+backward" and method not in AUTOGRAD):
                continue
            if skip_slow and method == "avg_pool2d" and case == "r=31" and mode == "forward+backward":
                row["note"] = "skipped (--skip-slow)"
                continue
            if mode == "forward":

                def fn(f=f) -> None:
                    with torch.no_grad():
                        f(x, r)

                setup = None
            else:
                xg = x.clone().requires_grad_(True)
                rg = r.clone().requires_grad_(case.startswith("per-pixel"))

                def fn(f=f, xg=xg, rg=rg) -> None:
                    f(xg, rg).backward(gout)

                def setup(xg=xg, rg=rg) -> None:
                    xg.grad = None
                    rg.grad = None

            row["timing"] = time_fn(fn, warmup=warmup, repeats=repeats, max_total_s=budget, setup=setup,
                                    label=f"box_filter {case}, {size}²×3", sub_label=f"{method}, {mode}",
                                    description=level or "peer")
    return rows


# ----------------------------------------------------------------------------------------------
# Peak memory, one subprocess per case.


def memory_child(spec: dict[str, Any]) -> dict[str, Any]:
    """Measure one case's peak resident memory (run inside a fresh subprocess).

    Args:
        spec: ``{"case", "size", "method", "threads", "simd"}`` (``simd``: the torchsat SIMD level to
            force, or ``None``).

    Returns:
        ``{"input_bytes", "rss_before_kib", "fwd_extra_kib", "fwd_retained_kib", "fwdbwd_extra_kib",
        "method_used"}`` (:func:`_peak_memory.peak_extra_kib`): peaks above the RSS before the call,
        and the RSS still held after the forward (output + tensors saved for backward).
    """
    torch.set_num_threads(spec["threads"])
    if cv2 is not None:
        cv2.setNumThreads(spec["threads"])
    if spec.get("simd") and torchsat is not None:
        torchsat._C.set_simd(spec["simd"])
    case, method = spec["case"], spec["method"]
    # Warm-up on a small input: lazy initialisation (thread pools, kernels) is not the op's memory.
    xs, rs, gs = make_inputs(64)
    fs = forward_fns(case, xs, rs)[method]
    if fs is None:
        raise RuntimeError(f"method {method!r} is not available for case {case!r} ({TORCHSAT_ERROR or 'no peer'})")
    grad = method in AUTOGRAD
    xs.requires_grad_(grad)
    rs.requires_grad_(grad and case.startswith("per-pixel"))
    out = fs(xs, rs)
    if grad:
        out.backward(gs)
    del xs, rs, gs, out, fs
    x, r, gout = make_inputs(spec["size"])
    f = forward_fns(case, x, r)[method]
    x.requires_grad_(grad)
    r.requires_grad_(grad and case.startswith("per-pixel"))
    result = peak_extra_kib(lambda: f(x, r), (lambda out: out.backward(gout)) if grad else None)
    return {"input_bytes": x.numel() * x.element_size(), **result}


def measure_memory(specs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Run :func:`memory_child` for every spec in its own subprocess.

    Args:
        specs: case descriptions.

    Returns:
        The specs, each updated with the child's result (or ``error``).
    """
    return run_children(__file__, specs)


def memory_specs(quick: bool, size: int, threads: int, level: str | None = None) -> list[dict[str, Any]]:
    """Return the memory cases: torchsat and the baseline at several sizes, other peers at ``size``.

    Args:
        quick: smaller sizes, fewer peers.
        size: the benchmark's image side.
        threads: thread count for the children.
        level: torchsat SIMD level the children force (``None``: their default).

    Returns:
        Case descriptions for :func:`measure_memory`.
    """
    sizes = [size // 4, size // 2, size] if not quick else [size // 2, size]
    specs = []
    for s in sizes:
        for case in ("per-pixel r∈[0,31]", "r=31"):
            for method in ("torchsat", "cumsum+gather"):
                specs.append({"case": case, "size": s, "method": method, "threads": threads, "simd": level})
    if not quick:
        for method in ("cv2", "kornia", "avg_pool2d", "scipy"):
            specs.append({"case": "r=7", "size": size, "method": method, "threads": threads, "simd": level})
        specs.append({"case": "r=7", "size": size, "method": "torchsat", "threads": threads, "simd": level})
    return specs


# ----------------------------------------------------------------------------------------------
# Report.


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="512²×3 image, fewer repeats (a smoke run)")
    parser.add_argument("--size", type=int, default=None, help="image side (default 2048, 512 with --quick)")
    parser.add_argument("--threads", type=int, default=2, help="thread count (default 2)")
    add_simd_argument(parser)
    parser.add_argument("--repeats", type=int, default=7, help="max timed calls per method and mode")
    parser.add_argument("--max-seconds", type=float, default=3.0, help="time budget per method and mode")
    parser.add_argument("--skip-slow", action="store_true", help="skip avg_pool2d forward+backward at r=31")
    parser.add_argument("--no-memory", action="store_true", help="skip the peak-memory subprocesses")
    parser.add_argument("--memory-only", action="store_true", help="measure peak memory only, no timings")
    parser.add_argument("--json", metavar="PATH", help="write the results as JSON")
    parser.add_argument("--plot", metavar="PATH", help="write a PNG bar chart")
    parser.add_argument("--compare", action="store_true", help="also print torch.utils.benchmark's Compare table")
    parser.add_argument("--radius-sweep", action="store_true", help="time per pixel against the box size instead")
    parser.add_argument("--memory-child", metavar="SPEC", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.memory_child:
        print(json.dumps(memory_child(json.loads(args.memory_child))))
        return 0
    if args.threads < 1:
        parser.error(f"argument --threads: expected a count >= 1, got {args.threads}")
    levels = resolve_simd(parser, args.simd)
    memory_level = levels[-1] if levels else None
    size = args.size or (512 if args.quick else 2048)
    warmup, repeats, budget = (1, 3, 0.5) if args.quick else (1, args.repeats, args.max_seconds)
    if args.radius_sweep:
        return radius_sweep_main(args, levels, size, warmup, repeats, budget)
    data: dict[str, Any] = {
        "benchmark": "bench_box_filter",
        "started": dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "machine": machine_info(levels=levels, threads=args.threads),
        "settings": {
            "size": size,
            "threads": args.threads,
            "simd_levels": levels,
            "memory_simd": None if args.no_memory else memory_level,
            "quick": args.quick,
            "warmup": warmup,
            "repeats": repeats,
            "max_seconds": budget,
        },
        "torchsat_error": TORCHSAT_ERROR,
        "checks": check_baseline(),
        "peers": [],
        "levels": {},
    }
    for lvl in levels:
        with simd(lvl):
            data["levels"][lvl] = {"simd": lvl, "threads": args.threads, "checks": check_torchsat(), "timings": []}
    with num_threads(args.threads):
        if not args.memory_only and torchsat is not None:
            # The process's first large allocations are slow to fault in (the kernel is still
            # assembling huge pages): 20 untimed calls settle it, so that the first timed case
            # is not penalised (measured: 28 ms for the first 7 calls at r=7, 12 ms afterwards).
            x_warm = make_inputs(size)[0]
            with torch.no_grad():
                for _ in range(20):
                    torchsat.box_filter(x_warm, 7.5)
            del x_warm
        timing = {"warmup": warmup, "repeats": repeats, "budget": budget, "skip_slow": args.skip_slow}
        for case in progress([] if args.memory_only else CASES, desc="bench_box_filter"):
            inputs = make_inputs(size)
            data["peers"] += time_case(case, inputs, PEERS, **timing)
            for lvl in levels:
                with simd(lvl):
                    data["levels"][lvl]["timings"] += time_case(case, inputs, TORCHSAT_METHODS, level=lvl, **timing)
    if not args.no_memory:
        data["memory"] = measure_memory(memory_specs(args.quick, size, args.threads, memory_level))
    report(data)
    if args.compare:
        print_compare("torch.utils.benchmark.Compare (median per call)")
    if args.json:
        print(f"wrote {write_json(args.json, data)}")
    if args.plot:
        plot(data, args.plot)
        print(f"wrote {args.plot}")
    return 0


def radius_sweep_main(args: argparse.Namespace, levels: list[str], size: int, warmup: int, repeats: int,
                      budget: float) -> int:
    from _radius_sweep import report_sweep, run_sweep

    data: dict[str, Any] = {
        "benchmark": "bench_box_filter --radius-sweep",
        "started": dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "machine": machine_info(levels=levels, threads=args.threads),
        "settings": {"size": size, "threads": args.threads, "simd_levels": levels, "quick": args.quick,
                     "warmup": warmup, "repeats": repeats, "max_seconds": budget},
    }
    with num_threads(args.threads):
        peers, per_level = run_sweep(size, levels or [None], quick=args.quick, warmup=warmup, repeats=repeats,
                                     budget=budget)
    data["peers"] = peers
    data["levels"] = {lvl: {"simd": lvl, "threads": args.threads, "timings": rows} for lvl, rows in per_level.items()}
    report_sweep(peers, per_level, size)
    if args.json:
        print(f"wrote {write_json(args.json, data)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
