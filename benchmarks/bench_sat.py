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
- ``auto`` and ``doubling``: ``torchsat.sat(x, algorithm=...)``;
- ``auto out=``: ``torchsat.sat(x, out=buf)`` into a table-sized buffer touched before timing
  (what a training loop that reuses its buffer pays; compare it with ``copy out``).

The peers do not depend on torchsat's SIMD level, so they are measured once; ``auto`` and
``doubling`` are measured once per level asked for with ``--simd`` (forced with
``torchsat._C.set_simd``), right after the peers of the same case.

A report, never a test: it prints the peers' times once, then one block per SIMD level (its
title names the level) with torchsat's times, its ratios against the peers of the same run and
the issue's targets, and, for several levels, a table comparing them. Every table's caption and
the JSON's ``machine`` record the CPU model, the SIMD levels it supports, the levels used, the
thread counts and the torch and torchsat versions.

Flags:
    --quick: 256², 1024² and 8×3×128² only, 1 warm-up call and 3 timed samples (a smoke run).
    --threads N [N ...]: thread counts, each case timed with each (default 1 2).
    --simd LEVEL|all: torchsat SIMD level to measure (scalar, avx2, avx512f), or ``all`` for
        every level this CPU supports (scalar first); default: the level in use. A level the
        CPU lacks is a usage error naming what it supports.
    --repeats N: max timed samples per method and case (default 15).
    --max-seconds S: time budget per method and case (default 1.5 s).
    --only TEXT [TEXT ...]: only the cases whose name contains a TEXT (e.g. ``4096 8x3``).
    --json PATH: write the results as JSON: ``machine`` (:func:`_common.machine_info`),
        ``settings``, ``peers`` (timing rows) and ``levels`` (level -> ``simd``, ``threads``,
        ``results``: torchsat's timing rows, ``targets``).
    --plot PATH: write a PNG bar chart (one bar per peer, one per torchsat method and level).

Example:
    .venv/bin/python benchmarks/bench_sat.py --json bench_sat.json --plot docs/images/bench_sat.png
    .venv/bin/python benchmarks/bench_sat.py --quick --simd all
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
    add_simd_argument,
    format_time,
    level_title,
    machine_info,
    machine_summary,
    num_threads,
    plot_grouped_bars,
    print_compare,
    print_table,
    progress,
    resolve_simd,
    run_caption,
    simd,
    time_fn,
    write_json,
)
from _tables import median_of, ratio, ratios, target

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
PEERS = ["copy in", "copy out", "clone out", "cumsum", "kornia", "cv2"]
TORCHSAT_METHODS = ["auto", "auto out=", "doubling"]
METHODS = PEERS + TORCHSAT_METHODS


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
        "auto out=": None,
        "doubling": None,
    }
    if cv2 is not None:
        planes = list(x.reshape(-1, x.shape[-2], x.shape[-1]).numpy())
        sdepth = cv2.CV_32F if x.dtype.is_floating_point else cv2.CV_32S
        methods["cv2"] = lambda: cv2_integral(planes, sdepth)
    if torchsat is not None and hasattr(torchsat, "sat"):
        methods["auto"] = lambda: torchsat.sat(x, algorithm="auto")
        buf = torch.zeros(out_shape, dtype=out_dtype)
        methods["auto out="] = lambda: torchsat.sat(x, out=buf)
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
    """Time the peers once and torchsat once per SIMD level, on every case; return the results.

    For each (case, dtype, threads) the peers are timed first, then ``auto`` and ``doubling``
    at every level of ``args.levels`` in turn (forced with :func:`_common.simd`), on the same
    input, so that a level's ratios compare with peers measured minutes, not hours, apart.

    Args:
        args: parsed command line, with ``levels`` (from :func:`_common.resolve_simd`) and
            ``started`` added.

    Returns:
        JSON-ready dict with ``benchmark``, ``started``, ``machine`` (:func:`_common.machine_info`:
        CPU, SIMD levels of the CPU and torchsat, levels measured, threads, torch and torchsat
        versions), ``settings``, ``torchsat_error``, ``peers`` (timing rows of the peers) and
        ``levels`` (level -> ``{"simd", "threads", "results"}``, the torchsat timing rows).
    """
    machine = machine_info(levels=args.levels, threads=args.threads)
    shapes = QUICK_SHAPES if args.quick else SHAPES
    if args.only:
        wanted = [w.replace("x", "×") for w in args.only]
        shapes = {k: v for k, v in shapes.items() if any(w in k for w in wanted)}
    warmup, repeats, budget = (1, 3, 0.2) if args.quick else (2, args.repeats, args.max_seconds)
    peers: list[dict[str, Any]] = []
    levels: dict[str, dict[str, Any]] = {
        lvl: {"simd": lvl, "threads": list(args.threads), "results": []} for lvl in args.levels
    }

    def measure(fn: Callable[[], Any] | None, row: dict[str, Any]) -> dict[str, Any]:
        if fn is None:
            row["timing"] = None
        else:
            column = f"{row.get('simd', 'peer')}, {row['threads']} thr"
            row["timing"] = time_fn(fn, warmup=warmup, repeats=repeats, max_total_s=budget,
                                    label=f"sat {row['case']} {row['dtype']}", sub_label=row["method"],
                                    description=column)
        return row

    cases = [(c, d, t) for c in shapes for d in DTYPES for t in args.threads]
    for case, dname, threads in progress(cases, desc="bench_sat"):
        x = make_input(shapes[case], DTYPES[dname])
        base = {"case": case, "shape": list(shapes[case]), "dtype": dname, "threads": threads}
        with num_threads(threads):
            methods = build_methods(x)
            for method in PEERS:
                peers.append(measure(methods[method], {**base, "method": method}))
            for lvl in args.levels:
                with simd(lvl):
                    check = check_values(x) if threads == args.threads[0] else ""
                    for method in TORCHSAT_METHODS:
                        row = {**base, "simd": lvl, "method": method, "check": check}
                        levels[lvl]["results"].append(measure(methods[method], row))
        del x
    return {
        "benchmark": "bench_sat",
        "started": args.started,
        "machine": machine,
        "settings": {
            "quick": args.quick,
            "warmup": warmup,
            "repeats": repeats,
            "max_seconds": budget,
            "threads": list(args.threads),
            "simd_levels": list(args.levels),
        },
        "torchsat_error": TORCHSAT_ERROR,
        "peers": peers,
        "levels": levels,
    }


def _rows(data: dict[str, Any], level: str | None) -> list[dict[str, Any]]:
    """The peers' rows plus one level's torchsat rows (just the peers for ``None``)."""
    return data["peers"] + (data["levels"][level]["results"] if level is not None else [])


def _stat(results: list[dict[str, Any]], case: str, dtype: str, threads: int, method: str, stat: str) -> float | None:
    return median_of(results, stat, case=case, dtype=dtype, threads=threads, method=method)


def _median(results: list[dict[str, Any]], case: str, dtype: str, threads: int, method: str) -> float | None:
    return _stat(results, case, dtype, threads, method, "median")


def _targets(res: list[dict[str, Any]], keys: list[tuple[str, str, int]]) -> list[dict[str, Any]]:
    """The issue's targets (2 threads) from one level's rows (peers included)."""
    targets: list[dict[str, Any]] = []

    def add(name: str, value: float | None, limit: float, upper: bool) -> None:
        targets.append({**target(name, value, limit, upper), "upper_bound": upper})

    t = 2
    for case in ("4096²", "8×3×512²"):
        if not any(k[0] == case and k[2] == t for k in keys):
            continue
        m = {name: _median(res, case, "float32", t, name) for name in METHODS}
        add(f"{case} float32 auto out=/copy out ≤ 1.3", ratio(m["auto out="], m["copy out"]), 1.3, True)
        if case == "4096²":
            add("4096² float32 auto/cv2 ≤ 1", ratio(m["auto"], m["cv2"]), 1.0, True)
    for case, dtype, threads in keys:
        if dtype == "uint8" and threads == t and case in ("1024²", "4096²", "8×3×512²"):
            add(
                f"{case} uint8 auto/cv2 ≤ 1",
                ratio(_median(res, case, dtype, t, "auto"), _median(res, case, dtype, t, "cv2")),
                1.0,
                True,
            )
    return targets


RATIOS = [
    ("auto/copy in", ("auto", "copy in")),
    ("auto/copy out", ("auto", "copy out")),
    ("auto/clone out", ("auto", "clone out")),
    ("out=/copy out", ("auto out=", "copy out")),
    ("cv2/auto", ("cv2", "auto")),
    ("cumsum/auto", ("cumsum", "auto")),
    ("kornia/auto", ("kornia", "auto")),
    ("doubling/copy in", ("doubling", "copy in")),
    ("doubling/auto", ("doubling", "auto")),
    ("cv2/copy in", ("cv2", "copy in")),
]
"""The ratio columns of the report: header, (numerator, denominator) methods."""

RATIO_HEADERS = ["case", "dtype", "threads"] + [header for header, _ in RATIOS]


def report(data: dict[str, Any]) -> dict[str, list[dict[str, Any]]]:
    """Print the peers' tables once, then one block per SIMD level; return the targets per level.

    Each level's block has torchsat's times (median and fastest call, with the value check),
    its ratios against the peers of the same run and the issue's targets; with more than one
    level, a last table compares ``auto`` across the levels. Every table's caption names the
    CPU, its SIMD levels, the level used, the threads and the torch version.

    Args:
        data: result of :func:`run`; each level's ``targets`` are stored into
            ``data["levels"][level]``.

    Returns:
        Level -> one dict per target with the measured ratio and whether it is met.
    """
    info = data["machine"]
    peers = data["peers"]
    keys = list(dict.fromkeys((r["case"], r["dtype"], r["threads"]) for r in peers))
    threads_seen = data["settings"]["threads"]
    print(f"# bench_sat — {data['started']}\n")
    print(machine_summary(info))
    if data["torchsat_error"]:
        print(f"torchsat import failed: {data['torchsat_error']}")
    print(f"settings: {data['settings']}\n")

    peer_caption = run_caption(info, None, threads_seen)
    rows = [[c, d, t] + [format_time(_median(peers, c, d, t, m)) for m in PEERS] for c, d, t in keys]
    print_table(
        ["case", "dtype", "threads"] + PEERS,
        rows,
        title="Peers, median time per call (measured once: they do not use torchsat's SIMD level)",
        caption=peer_caption,
    )
    rows = [[c, d, t] + [format_time(_stat(peers, c, d, t, m, "min")) for m in PEERS] for c, d, t in keys]
    print_table(["case", "dtype", "threads"] + PEERS, rows, title="Peers, fastest call (min)", caption=peer_caption)
    if len(set(threads_seen)) > 1:
        lo, hi = min(threads_seen), max(threads_seen)
        disturbed = []
        for case, dtype, _ in keys:
            a, b = _median(peers, case, dtype, lo, "copy in"), _median(peers, case, dtype, hi, "copy in")
            if a and b and b > 1.5 * a and (case, dtype) not in disturbed:
                disturbed.append((case, dtype))
        if disturbed:
            print(
                f"WARNING: the {hi}-thread copy is more than 1.5x slower than the {lo}-thread copy for "
                + ", ".join(f"{c} {d}" for c, d in disturbed)
                + ": other processes are competing for the cores (see the load average), and "
                f"{hi}-thread timings of parallel ops are not meaningful in this run.\n"
            )

    all_targets: dict[str, list[dict[str, Any]]] = {}
    for lvl, block in data["levels"].items():
        res = _rows(data, lvl)
        caption = run_caption(info, lvl, threads_seen)
        print(f"## SIMD level {lvl}\n")
        trows = []
        for case, dtype, threads in keys:
            checks = {
                r["check"] for r in block["results"] if (r["case"], r["dtype"], r["method"]) == (case, dtype, "auto")
            }
            trows.append(
                [case, dtype, threads]
                + [format_time(_median(res, case, dtype, threads, m)) for m in TORCHSAT_METHODS]
                + [format_time(_stat(res, case, dtype, threads, m, "min")) for m in TORCHSAT_METHODS]
                + [", ".join(sorted(c for c in checks if c))]
            )
        print_table(
            ["case", "dtype", "threads"] + TORCHSAT_METHODS + [f"{m} (min)" for m in TORCHSAT_METHODS] + ["values"],
            trows,
            title=level_title("torchsat.sat, median time per call (and fastest)", lvl),
            caption=caption,
        )
        rrows = []
        for case, dtype, threads in keys:
            m = {name: _median(res, case, dtype, threads, name) for name in METHODS}
            rrows.append([case, dtype, threads, *ratios(m, [pair for _, pair in RATIOS])])
        print_table(
            RATIO_HEADERS,
            rrows,
            title=level_title(
                "Ratios against the peers (a/b > 1 means a is slower; cv2/auto = how many times faster auto is)", lvl
            ),
            caption=caption,
        )
        targets = _targets(res, keys)
        block["targets"] = targets
        all_targets[lvl] = targets
        if not targets:
            continue  # no 2-thread timings of the target cases in this run
        print_table(
            ["target (2 threads)", "measured", "met"],
            [[x["target"], x["measured"], {True: "yes", False: "NO", None: "—"}[x["met"]]] for x in targets],
            title=level_title("Targets", lvl),
            caption=run_caption(info, lvl, 2),
        )

    levels = list(data["levels"])
    if len(levels) > 1:
        lowest = levels[0]
        srows = []
        for case, dtype, threads in keys:
            med = {lvl: _median(_rows(data, lvl), case, dtype, threads, "auto") for lvl in levels}
            srows.append(
                [case, dtype, threads]
                + [format_time(med[lvl]) for lvl in levels]
                + [ratio(med[lowest], med[lvl]) for lvl in levels[1:]]
                + [ratio(med[lvl], _median(peers, case, dtype, threads, "copy in")) for lvl in levels]
            )
        print_table(
            ["case", "dtype", "threads"]
            + [f"auto {lvl}" for lvl in levels]
            + [f"{lowest}/{lvl}" for lvl in levels[1:]]
            + [f"{lvl}/copy in" for lvl in levels],
            srows,
            title="torchsat.sat auto across SIMD levels (lowest/level > 1: the level is that many times faster)",
            caption=run_caption(info, ", ".join(levels), threads_seen),
        )
    return all_targets


def plot(data: dict[str, Any], path: str) -> None:
    """Save a grouped bar chart of the median times (one panel per thread count).

    The peers have one bar each; torchsat's methods one per SIMD level measured (labelled
    ``auto (avx2)`` and so on when more than one level was measured).

    Args:
        data: result of :func:`run`.
        path: PNG file.
    """
    levels = list(data["levels"])
    threads = sorted({r["threads"] for r in data["peers"]}, reverse=True)
    panels = {}
    for t in threads:
        cats = list(dict.fromkeys(f"{r['case']} {r['dtype']}" for r in data["peers"] if r["threads"] == t))
        series = {}

        def values(res: list[dict[str, Any]], method: str, cats: list[str] = cats, t: int = t) -> list[float | None]:
            vals = []
            for c in cats:
                case, dtype = c.rsplit(" ", 1)
                v = _median(res, case, dtype, t, method)
                vals.append(None if v is None else v * 1e3)
            return vals

        for m in PEERS:
            series[m] = values(data["peers"], m)
        for lvl in levels:
            for m in TORCHSAT_METHODS:
                series[m if len(levels) == 1 else f"{m} ({lvl})"] = values(data["levels"][lvl]["results"], m)
        panels[f"{t} thread{'s' if t > 1 else ''}"] = (cats, series)
    first, *rest = panels.items()
    simd_text = ", ".join(levels) or "n/a"
    plot_grouped_bars(
        path,
        first[1][0],
        first[1][1],
        title=f"torchsat.sat vs peers — {first[0]}, SIMD {simd_text} ({data['machine']['cpu']})",
        ylabel="median time [ms]",
        panels=dict(rest),
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="small sizes and 3 repeats (a smoke run)")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="thread counts (default 1 2)")
    add_simd_argument(parser)
    parser.add_argument("--repeats", type=int, default=15, help="max timed samples per method (default 15)")
    parser.add_argument(
        "--max-seconds", type=float, default=1.5, help="time budget per method and case (default 1.5 s)"
    )
    parser.add_argument("--only", nargs="+", metavar="TEXT", help="only cases whose name contains TEXT (e.g. 4096 8x3)")
    parser.add_argument("--json", metavar="PATH", help="write the results as JSON")
    parser.add_argument("--plot", metavar="PATH", help="write a PNG bar chart")
    parser.add_argument("--compare", action="store_true", help="also print torch.utils.benchmark's Compare table")
    args = parser.parse_args(argv)
    if any(t < 1 for t in args.threads):
        parser.error(f"argument --threads: expected counts >= 1, got {args.threads}")
    args.levels = resolve_simd(parser, args.simd)
    args.started = dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    data = run(args)
    report(data)
    if args.compare:
        print_compare("torch.utils.benchmark.Compare (median per call)")
    if args.json:
        print(f"wrote {write_json(args.json, data)}")
    if args.plot:
        plot(data, args.plot)
        print(f"wrote {args.plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
