"""Benchmark summed-area tables: torchsat.sat against the peers a PyTorch user can call.

Measures, in one run, median times for single planes of 256², 1024², 4096² and an 8×3×512²
batch, in float32 and uint8, with 1 and 2 threads, of

- ``copy in``: ``dst.copy_(src)`` of the input's bytes into a preallocated tensor (the memory
  bandwidth floor named by the issue: a SAT must at least read the input and write as much);
- ``copy out``: ``dst.copy_(src)`` of an output-sized buffer (``(..., H+1, W+1)`` in the
  output dtype: float32 for float32, int64 for uint8), the floor for writing the table;
- ``clone out``: ``src.clone()`` of that output-sized buffer (allocation + page faults + copy,
  what any op that returns a fresh tensor pays at least);
- ``cumsum``: ``x.cumsum(-1).cumsum(-2)`` (uint8 promotes to int64);
- ``kornia``: ``kornia.enhance.integral_image`` (cumsum along -2 then -1);
- ``cv2``: ``cv2.integral`` (float32 -> CV_32F table, uint8 -> CV_32S table, i.e. half the bytes
  of torchsat's int64), looping over planes for batches;
- ``auto`` and ``doubling``: ``torchsat.sat(x, algorithm=...)``.

A report, never a test: it prints a markdown table of times, one of ratios, and the issue's
targets with the measured ratio; ``--json`` and ``--plot`` save them.

Example:
    .venv/bin/python benchmarks/bench_sat.py --json bench_sat.json --plot docs/images/bench_sat.png
    .venv/bin/python benchmarks/bench_sat.py --quick
"""

from __future__ import annotations

import argparse
import datetime as dt
import sys
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from _common import (
    calibrate_number,
    format_time,
    machine_info,
    machine_summary,
    num_threads,
    plot_grouped_bars,
    print_table,
    progress,
    time_fn,
    write_json,
)

try:
    import cv2
except ImportError:  # benchmark-only dependency
    cv2 = None
try:
    import kornia
except ImportError:
    kornia = None
try:
    import torchsat
except Exception as exc:  # noqa: BLE001 - report the benchmark without torchsat
    torchsat = None
    TORCHSAT_ERROR = f"{type(exc).__name__}: {exc}"
else:
    TORCHSAT_ERROR = ""

SHAPES: dict[str, tuple[int, ...]] = {
    "256²": (256, 256),
    "1024²": (1024, 1024),
    "4096²": (4096, 4096),
    "8×3×512²": (8, 3, 512, 512),
}
QUICK_SHAPES: dict[str, tuple[int, ...]] = {
    "256²": (256, 256),
    "1024²": (1024, 1024),
    "8×3×128²": (8, 3, 128, 128),
}
DTYPES = {"float32": torch.float32, "uint8": torch.uint8}
METHODS = ["copy in", "copy out", "clone out", "cumsum", "kornia", "cv2", "auto", "doubling"]


def make_input(shape: tuple[int, ...], dtype: torch.dtype, seed: int = 0) -> torch.Tensor:
    """Return a contiguous random image: uniform [0, 1) for floats, [0, 255] for uint8.

    Args:
        shape: ``(..., H, W)``.
        dtype: ``torch.float32`` or ``torch.uint8``.
        seed: generator seed.

    Returns:
        The tensor.

    Example:
        >>> make_input((2, 3), torch.uint8).dtype
        torch.uint8
    """
    g = torch.Generator().manual_seed(seed)
    if dtype.is_floating_point:
        return torch.rand(shape, generator=g, dtype=dtype)
    return torch.randint(0, 256, shape, generator=g, dtype=dtype)


def cv2_integral(planes: list[np.ndarray], sdepth: int) -> list[np.ndarray]:
    """Run ``cv2.integral`` on every plane (what a user does for a batch).

    Args:
        planes: 2-D numpy arrays.
        sdepth: OpenCV depth of the table (``cv2.CV_32F``, ``cv2.CV_32S``, ...).

    Returns:
        One ``(H+1, W+1)`` table per plane.
    """
    return [cv2.integral(p, sdepth=sdepth) for p in planes]


def build_methods(x: torch.Tensor) -> dict[str, Callable[[], Any] | None]:
    """Return the callables to time for input ``x`` (``None`` where a peer is unavailable).

    Args:
        x: contiguous ``(..., H, W)`` input.

    Returns:
        Method name -> zero-argument callable.
    """
    out_dtype = torch.float32 if x.dtype.is_floating_point else torch.int64
    out_shape = (*x.shape[:-2], x.shape[-2] + 1, x.shape[-1] + 1)
    src_in, dst_in = x.clone(), torch.empty_like(x)
    src_out = torch.ones(out_shape, dtype=out_dtype)
    dst_out = torch.empty_like(src_out)
    methods: dict[str, Callable[[], Any] | None] = {
        "copy in": lambda: dst_in.copy_(src_in),
        "copy out": lambda: dst_out.copy_(src_out),
        "clone out": lambda: src_out.clone(),
        "cumsum": lambda: x.cumsum(-1).cumsum(-2),
        "kornia": (lambda: kornia.enhance.integral_image(x)) if kornia is not None else None,
        "cv2": None,
        "auto": None,
        "doubling": None,
    }
    if cv2 is not None:
        planes = list(x.reshape(-1, x.shape[-2], x.shape[-1]).numpy())
        sdepth = cv2.CV_32F if x.dtype.is_floating_point else cv2.CV_32S
        methods["cv2"] = lambda: cv2_integral(planes, sdepth)
    if torchsat is not None and hasattr(torchsat, "sat"):
        methods["auto"] = lambda: torchsat.sat(x, algorithm="auto")
        methods["doubling"] = lambda: torchsat.sat(x, algorithm="doubling")
    return methods


def check_values(x: torch.Tensor) -> str:
    """Compare both torchsat algorithms with a float64 / int64 cumsum reference (untimed).

    Integer input must match exactly. Float input is checked twice: with ``dtype=torch.float64``
    (tolerance 1e-12 of the largest entry, which catches any indexing error) and in float32,
    where the summation order alone moves entries by up to about (H + W)·2⁻²⁴ of the largest
    one; that relative error is reported.

    Args:
        x: the benchmark input.

    Returns:
        ``"ok"`` (with the float32 relative error), ``"n/a"`` without torchsat, or a short
        description of what is wrong.
    """
    if torchsat is None or not hasattr(torchsat, "sat"):
        return "n/a"
    wide = torch.float64 if x.dtype.is_floating_point else torch.int64
    ref = torch.nn.functional.pad(x.to(wide).cumsum(-1).cumsum(-2), (1, 0, 1, 0))
    scale = ref.abs().max().item() or 1.0
    h, w = x.shape[-2:]
    problems, notes = [], []
    for algo in ("auto", "doubling"):
        try:
            s = torchsat.sat(x, algorithm=algo)
            if s.shape != ref.shape:
                problems.append(f"{algo}: shape {tuple(s.shape)} != {tuple(ref.shape)}")
                continue
            if not x.dtype.is_floating_point:
                if not torch.equal(s, ref):
                    problems.append(f"{algo}: not equal to the int64 reference")
                continue
            rel32 = (s.double() - ref).abs().max().item() / scale
            if rel32 > (h + w) * 2.0**-24:
                problems.append(f"{algo}: float32 rel err {rel32:.2g} > (H+W)·2⁻²⁴")
            s64 = torchsat.sat(x, algorithm=algo, dtype=torch.float64)
            rel64 = (s64 - ref).abs().max().item() / scale
            if rel64 > 1e-12:
                problems.append(f"{algo}: dtype=float64 rel err {rel64:.2g} > 1e-12")
            notes.append(f"{algo} f32 rel err {rel32:.1g}")
        except Exception as exc:  # noqa: BLE001 - a report, not a test: say what failed
            problems.append(f"{algo}: {type(exc).__name__}: {str(exc).splitlines()[0][:80]}")
    if problems:
        return "; ".join(problems)
    return "ok" + (f" ({', '.join(notes)})" if notes else "")


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Time every method on every case and return the results.

    Args:
        args: parsed command line.

    Returns:
        JSON-ready dict with ``machine``, ``started``, ``settings`` and ``results``.
    """
    shapes = QUICK_SHAPES if args.quick else SHAPES
    if args.only:
        wanted = [w.replace("x", "×") for w in args.only]
        shapes = {k: v for k, v in shapes.items() if any(w in k for w in wanted)}
    warmup, repeats, budget = (1, 3, 0.2) if args.quick else (2, args.repeats, args.max_seconds)
    results: list[dict[str, Any]] = []
    cases = [(c, d, t) for c in shapes for d in DTYPES for t in args.threads]
    for case, dname, threads in progress(cases, desc="bench_sat"):
        x = make_input(shapes[case], DTYPES[dname])
        with num_threads(threads):
            check = check_values(x) if threads == args.threads[0] else ""
            for method, fn in build_methods(x).items():
                row: dict[str, Any] = {
                    "case": case,
                    "shape": list(shapes[case]),
                    "dtype": dname,
                    "threads": threads,
                    "method": method,
                    "check": check if method in ("auto", "doubling") else "",
                }
                if fn is None:
                    row["timing"] = None
                else:
                    number = calibrate_number(fn, target_s=2e-3, max_number=200)
                    row["number"] = number
                    row["timing"] = time_fn(fn, warmup=warmup, repeats=repeats, max_total_s=budget, number=number)
                results.append(row)
        del x
    return {
        "benchmark": "bench_sat",
        "started": args.started,
        "machine": machine_info(),
        "settings": {"quick": args.quick, "warmup": warmup, "repeats": repeats, "max_seconds": budget},
        "torchsat_error": TORCHSAT_ERROR,
        "results": results,
    }


def _stat(results: list[dict[str, Any]], case: str, dtype: str, threads: int, method: str, stat: str) -> float | None:
    for r in results:
        if (r["case"], r["dtype"], r["threads"], r["method"]) == (case, dtype, threads, method):
            t = r["timing"]
            return None if t is None else getattr(t, stat)
    return None


def _median(results: list[dict[str, Any]], case: str, dtype: str, threads: int, method: str) -> float | None:
    return _stat(results, case, dtype, threads, method, "median")


def _ratio(a: float | None, b: float | None) -> float | None:
    return None if a is None or b is None or b == 0 else a / b


def report(data: dict[str, Any]) -> list[dict[str, Any]]:
    """Print the tables and the targets; return the target rows.

    Args:
        data: result of :func:`run`.

    Returns:
        One dict per target with the measured ratio and whether it is met.
    """
    res = data["results"]
    keys = list(dict.fromkeys((r["case"], r["dtype"], r["threads"]) for r in res))
    print(f"# bench_sat — {data['started']}\n")
    print(machine_summary(data["machine"]))
    if data["torchsat_error"]:
        print(f"torchsat import failed: {data['torchsat_error']}")
    print(f"settings: {data['settings']}\n")

    rows = []
    for case, dtype, threads in keys:
        rows.append([case, dtype, threads] + [format_time(_median(res, case, dtype, threads, m)) for m in METHODS])
    print_table(["case", "dtype", "threads"] + METHODS, rows, title="Median time per call")
    rows = []
    for case, dtype, threads in keys:
        rows.append([case, dtype, threads] + [format_time(_stat(res, case, dtype, threads, m, "min")) for m in METHODS])
    print_table(["case", "dtype", "threads"] + METHODS, rows, title="Fastest call (min), for comparison")
    threads_seen = sorted({k[2] for k in keys})
    if len(threads_seen) > 1:
        lo, hi = threads_seen[0], threads_seen[-1]
        disturbed = []
        for case, dtype, _ in keys:
            a, b = _median(res, case, dtype, lo, "copy in"), _median(res, case, dtype, hi, "copy in")
            if a and b and b > 1.5 * a and (case, dtype) not in disturbed:
                disturbed.append((case, dtype))
        if disturbed:
            print(
                f"WARNING: the {hi}-thread copy is more than 1.5x slower than the {lo}-thread copy for "
                + ", ".join(f"{c} {d}" for c, d in disturbed)
                + ": other processes are competing for the cores (see the load average), and "
                f"{hi}-thread timings of parallel ops are not meaningful in this run.\n"
            )

    rrows = []
    for case, dtype, threads in keys:
        m = {name: _median(res, case, dtype, threads, name) for name in METHODS}
        checks = {r["check"] for r in res if (r["case"], r["dtype"], r["method"]) == (case, dtype, "auto")}
        rrows.append(
            [
                case,
                dtype,
                threads,
                _ratio(m["auto"], m["copy in"]),
                _ratio(m["auto"], m["copy out"]),
                _ratio(m["auto"], m["clone out"]),
                _ratio(m["cv2"], m["auto"]),
                _ratio(m["cumsum"], m["auto"]),
                _ratio(m["kornia"], m["auto"]),
                _ratio(m["doubling"], m["copy in"]),
                _ratio(m["doubling"], m["auto"]),
                _ratio(m["cv2"], m["copy in"]),
                ", ".join(sorted(c for c in checks if c)),
            ]
        )
    print_table(
        [
            "case",
            "dtype",
            "threads",
            "auto/copy in",
            "auto/copy out",
            "auto/clone out",
            "cv2/auto",
            "cumsum/auto",
            "kornia/auto",
            "doubling/copy in",
            "doubling/auto",
            "cv2/copy in",
            "values",
        ],
        rrows,
        title="Ratios (a/b > 1 means a is slower; cv2/auto = how many times faster auto is than cv2)",
    )

    targets = []

    def target(name: str, value: float | None, limit: float, upper: bool) -> None:
        met = None if value is None else (value <= limit if upper else value >= limit)
        targets.append({"target": name, "measured": value, "limit": limit, "upper_bound": upper, "met": met})

    t = 2
    for case in ("4096²", "8×3×512²"):
        if not any(k[0] == case and k[2] == t for k in keys):
            continue
        m = {name: _median(res, case, "float32", t, name) for name in METHODS}
        target(
            f"{case} float32 auto/copy in ≤ {1.3 if case == '4096²' else 1.5}",
            _ratio(m["auto"], m["copy in"]),
            1.3 if case == "4096²" else 1.5,
            True,
        )
        if case == "4096²":
            target("4096² float32 cv2/auto ≥ 2", _ratio(m["cv2"], m["auto"]), 2.0, False)
            target("4096² float32 cumsum/auto ≥ 25", _ratio(m["cumsum"], m["auto"]), 25.0, False)
    for case, dtype, threads in keys:
        if dtype == "uint8" and threads == t:
            target(
                f"{case} uint8 auto/cv2 ≤ 1",
                _ratio(_median(res, case, dtype, t, "auto"), _median(res, case, dtype, t, "cv2")),
                1.0,
                True,
            )
    print_table(
        ["target (2 threads)", "measured", "met"],
        [[x["target"], x["measured"], {True: "yes", False: "NO", None: "—"}[x["met"]]] for x in targets],
        title="Targets of issue 2",
    )
    return targets


def plot(data: dict[str, Any], path: str) -> None:
    """Save a grouped bar chart of the median times (one panel per thread count).

    Args:
        data: result of :func:`run`.
        path: PNG file.
    """
    res = data["results"]
    threads = sorted({r["threads"] for r in res}, reverse=True)
    panels = {}
    for t in threads:
        cats = list(dict.fromkeys(f"{r['case']} {r['dtype']}" for r in res if r["threads"] == t))
        series = {}
        for m in METHODS:
            vals = []
            for c in cats:
                case, dtype = c.rsplit(" ", 1)
                v = _median(res, case, dtype, t, m)
                vals.append(None if v is None else v * 1e3)
            series[m] = vals
        panels[f"{t} thread{'s' if t > 1 else ''}"] = (cats, series)
    first, *rest = panels.items()
    plot_grouped_bars(
        path,
        first[1][0],
        first[1][1],
        title=f"torchsat.sat vs peers — {first[0]} ({data['machine']['cpu']})",
        ylabel="median time [ms]",
        panels=dict(rest),
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="small sizes and 3 repeats (a smoke run)")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="thread counts (default 1 2)")
    parser.add_argument("--repeats", type=int, default=15, help="max timed samples per method (default 15)")
    parser.add_argument(
        "--max-seconds", type=float, default=1.5, help="time budget per method and case (default 1.5 s)"
    )
    parser.add_argument("--only", nargs="+", metavar="TEXT", help="only cases whose name contains TEXT (e.g. 4096 8x3)")
    parser.add_argument("--json", metavar="PATH", help="write the results as JSON")
    parser.add_argument("--plot", metavar="PATH", help="write a PNG bar chart")
    args = parser.parse_args(argv)
    args.started = dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    data = run(args)
    data["targets"] = report(data)
    if args.json:
        print(f"wrote {write_json(args.json, data)}")
    if args.plot:
        plot(data, args.plot)
        print(f"wrote {args.plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
