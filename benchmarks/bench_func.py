"""Cost of torch.func transforms over torchsat: vmap against one batched call, per-sample gradients, layouts.

``box_filter`` over ``--batch`` images of ``3 x --size²`` (float32, default 64 x 3 x 128²):

- ``one call``: ``box_filter(x, r)`` on the whole ``(B, 3, H, W)`` batch (the reference);
- ``vmap``: ``torch.func.vmap(lambda xi: box_filter(xi, r))(x)`` (the batching rule folds the
  vmapped dimension into the leading dimensions: one operator call);
- ``loop``: ``torch.stack([box_filter(xi, r) for xi in x])``, what a per-sample fallback costs;
- ``copy``: ``x.clone()``, the memory-bandwidth floor.

Each for a scalar radius (2.5) and a per-pixel radius map per sample (``(B, 1, H, W)``, vmapped
with the images). Also forward+backward: ``vmap(grad(loss))`` per-sample image gradients against
``grad`` of the batch loss, and a channels-last batch against a contiguous one (the result and
the gradients keep the layout): ``box_filter`` forward and forward+backward (the image gradient,
and for a radius tensor its gradient too, from an output gradient in the image's layout) for a
scalar radius, a per-pixel map and a radius per channel (``(3, 1, 1)``), and ``sat``. The
targets: ``vmap`` <= 1.1x ``one call``, and channels-last <= 1.1x contiguous.

The methods of a case are timed in turns, one call each per round (``--repeats`` rounds after
``--warmup`` untimed calls each), so that a change of load on a shared machine moves them
together. A report, never a test. Every table's caption names the CPU, the SIMD level, the thread count
and the torch version.

Flags:
    --quick: 8 x 3 x 64², 1 warm-up call, 3 timed calls (a smoke run).
    --batch N, --size S: the batch (default 64) and the image size (default 128).
    --threads N: thread count (default 2).
    --simd LEVEL|all: torchsat SIMD level(s) to measure (see benchmarks/README.md).
    --repeats N, --warmup N: timed calls (default 15) and untimed calls (default 3) per row.
    --json PATH: write the results as JSON (``machine``, ``settings``, ``levels``: level ->
        ``results`` rows with ``median_s`` and ``timing``, and ``targets``).

Example:
    python benchmarks/bench_func.py --threads 2 --json out/bench_func.json
"""

from __future__ import annotations

import argparse
import datetime as dt
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from _common import (
    Timing,
    add_simd_argument,
    format_time,
    level_title,
    machine_info,
    num_threads,
    print_table,
    resolve_simd,
    run_caption,
    simd,
    time_fn,
    write_json,
)
from torch.func import grad, vmap

import torchsat

DEFAULTS = {"batch": 64, "size": 128, "repeats": 15, "warmup": 3}
QUICK = {"batch": 8, "size": 64, "repeats": 3, "warmup": 1}
TARGET = 1.1  # vmap / one call, channels-last / contiguous


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="8 x 3 x 64², 3 repeats (a smoke run)")
    p.add_argument("--batch", type=int, default=None, help="images per batch (default 64)")
    p.add_argument("--size", type=int, default=None, help="image size (default 128)")
    p.add_argument("--threads", type=int, default=2, help="thread count (default 2)")
    add_simd_argument(p)
    p.add_argument("--repeats", type=int, default=None, help="max timed calls per row (default 15)")
    p.add_argument("--warmup", type=int, default=None, help="untimed calls per row (default 3)")
    p.add_argument("--json", type=Path, default=None, help="write the results as JSON")
    args = p.parse_args(argv)
    for key, value in (QUICK if args.quick else DEFAULTS).items():
        if getattr(args, key) is None:
            setattr(args, key, value)
    if args.threads < 1:
        p.error(f"argument --threads: expected a count >= 1, got {args.threads}")
    args.levels = resolve_simd(p, args.simd)
    return args


def rows(args: argparse.Namespace) -> list[dict[str, Any]]:
    """Time every row once; return them with their medians."""
    gen = torch.Generator().manual_seed(0)
    x = torch.rand(args.batch, 3, args.size, args.size, generator=gen)
    radius_map = torch.rand(args.batch, 1, args.size, args.size, generator=gen, dtype=torch.float64) * 4
    w = torch.randn(x.shape, generator=gen)
    x_cl = x.contiguous(memory_format=torch.channels_last)
    w_cl = w.contiguous(memory_format=torch.channels_last)
    x_req, x_cl_req = x.clone().requires_grad_(), x_cl.clone().requires_grad_()
    r_req = radius_map.clone().requires_grad_()
    radius_c = 0.5 + 3.5 * torch.rand(3, 1, 1, generator=gen, dtype=torch.float64)  # a radius per channel
    rc_req = radius_c.clone().requires_grad_()

    def fwd_bwd(xi: torch.Tensor, r: torch.Tensor | float, wi: torch.Tensor) -> tuple[torch.Tensor, ...]:
        leaves = (xi, r) if isinstance(r, torch.Tensor) else (xi,)
        return torch.autograd.grad(torchsat.box_filter(xi, r), leaves, wi)

    def loss(xi: torch.Tensor, r: torch.Tensor | float, wi: torch.Tensor) -> torch.Tensor:
        return (torchsat.box_filter(xi, r) * wi).sum()

    cases: list[tuple[str, str, Callable[[], Any]]] = [
        ("scalar radius", "one call", lambda: torchsat.box_filter(x, 2.5)),
        ("scalar radius", "vmap", lambda: vmap(lambda xi: torchsat.box_filter(xi, 2.5))(x)),
        ("scalar radius", "loop", lambda: torch.stack([torchsat.box_filter(xi, 2.5) for xi in x])),
        ("scalar radius", "copy", lambda: x.clone()),
        ("per-pixel radius", "one call", lambda: torchsat.box_filter(x, radius_map)),
        ("per-pixel radius", "vmap", lambda: vmap(torchsat.box_filter)(x, radius_map)),
        (
            "per-pixel radius",
            "loop",
            lambda: torch.stack([torchsat.box_filter(xi, ri) for xi, ri in zip(x, radius_map)]),
        ),
        ("fwd+bwd, image grad", "one call", lambda: grad(loss)(x, 2.5, w)),
        ("fwd+bwd, image grad", "vmap", lambda: vmap(grad(loss), in_dims=(0, None, 0))(x, 2.5, w)),
        ("channels-last, scalar radius", "contiguous", lambda: torchsat.box_filter(x, 2.5)),
        ("channels-last, scalar radius", "channels-last", lambda: torchsat.box_filter(x_cl, 2.5)),
        ("channels-last, per-pixel radius", "contiguous", lambda: torchsat.box_filter(x, radius_map)),
        ("channels-last, per-pixel radius", "channels-last", lambda: torchsat.box_filter(x_cl, radius_map)),
        ("channels-last, radius per channel", "contiguous", lambda: torchsat.box_filter(x, radius_c)),
        ("channels-last, radius per channel", "channels-last", lambda: torchsat.box_filter(x_cl, radius_c)),
        ("channels-last, fwd+bwd, scalar radius", "contiguous", lambda: fwd_bwd(x_req, 2.5, w)),
        ("channels-last, fwd+bwd, scalar radius", "channels-last", lambda: fwd_bwd(x_cl_req, 2.5, w_cl)),
        ("channels-last, fwd+bwd, per-pixel radius", "contiguous", lambda: fwd_bwd(x_req, r_req, w)),
        ("channels-last, fwd+bwd, per-pixel radius", "channels-last", lambda: fwd_bwd(x_cl_req, r_req, w_cl)),
        ("channels-last, fwd+bwd, radius per channel", "contiguous", lambda: fwd_bwd(x_req, rc_req, w)),
        ("channels-last, fwd+bwd, radius per channel", "channels-last", lambda: fwd_bwd(x_cl_req, rc_req, w_cl)),
        ("channels-last, sat", "contiguous", lambda: torchsat.sat(x)),
        ("channels-last, sat", "channels-last", lambda: torchsat.sat(x_cl)),
    ]
    # the methods of a case are timed in turns (one call each per round), so that a change of load
    # on a shared machine moves them together and their ratios stay meaningful
    out = []
    for case in dict.fromkeys(c for c, _, _ in cases):
        methods = [(m, fn) for c, m, fn in cases if c == case]
        for _, fn in methods:
            time_fn(fn, warmup=args.warmup, repeats=1)
        times: dict[str, list[float]] = {m: [] for m, _ in methods}
        for _ in range(args.repeats):
            for m, fn in methods:
                times[m].append(time_fn(fn, warmup=0, repeats=1).times[0])
        for m, _ in methods:
            t = Timing(times[m], args.warmup)
            out.append({"case": case, "method": m, "median_s": t.median, "timing": t})
    return out


def targets(results: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The ratios vmap / one call and channels-last / contiguous, per case with both (``targets``)."""
    med = {(r["case"], r["method"]): r["median_s"] for r in results}
    out = []
    for case in dict.fromkeys(r["case"] for r in results):
        for num, den in (("vmap", "one call"), ("channels-last", "contiguous")):
            if (case, num) in med and (case, den) in med:
                ratio = med[(case, num)] / med[(case, den)]
                out.append({"target": f"{num} / {den}, {case} <= {TARGET}", "measured": ratio, "met": ratio <= TARGET})
    return out


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    machine = machine_info(levels=args.levels, threads=args.threads)
    started = dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    settings = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}
    data: dict[str, Any] = {
        "benchmark": "bench_func",
        "started": started,
        "machine": machine,
        "settings": settings,
        "levels": {},
    }
    with num_threads(args.threads):
        for lvl in args.levels:
            with simd(lvl):
                res = rows(args)
            data["levels"][lvl] = {"simd": lvl, "threads": args.threads, "results": res, "targets": targets(res)}
    shape = f"{args.batch} x 3 x {args.size}²"
    for lvl, block in data["levels"].items():
        res = block["results"]
        base = {r["case"]: r["median_s"] for r in res if r["method"] in ("one call", "contiguous")}
        print_table(
            ["case", "method", "median", "x first row"],
            [[r["case"], r["method"], format_time(r["median_s"]), r["median_s"] / base[r["case"]]] for r in res],
            title=level_title(f"box_filter over {shape} (float32) under torch.func", lvl, args.threads),
            caption=run_caption(machine, lvl, args.threads),
        )
        print_table(
            ["target", "measured", "met"],
            [[t["target"], t["measured"], "yes" if t["met"] else "no"] for t in block["targets"]],
            title=level_title("targets", lvl, args.threads),
        )
    if args.json is not None:
        print(f"wrote {write_json(args.json, data)}")


if __name__ == "__main__":
    main()
