"""Guided filter: torchsat.guided_filter against kornia.filters.guided_blur and a cumsum guided filter.

The case of the target: a colour guide and a colour input, 3 x S² float32 (S = 2048 by default),
He et al.'s radius r = 8 (17 x 17 windows), eps = 1e-2, 2 threads; forward, and forward + backward
(gradients for the guide and the input). The cumsum peer is the guided filter as people write it in
PyTorch (DeepGuidedFilter's formulation): box sums by two cumulative sums and a difference of
shifted slices, divided by a box-sum of ones (the normalize border). The float32 error of each
method is measured against torchsat in float64 on the same inputs.

Run: ``python benchmarks/bench_guided.py [--size 2048] [--threads 2] [--json PATH]``.
"""

from __future__ import annotations

import argparse
import datetime as dt
import sys

import torch
from _common import format_time, machine_info, num_threads, print_table, run_caption, time_fn, write_json
from _tables import target

import torchsat


def _box_sum_cumsum(x: torch.Tensor, r: int) -> torch.Tensor:
    """(2r+1)² box sums with the box clipped to the image, by cumulative sums (DeepGuidedFilter's way)."""

    def along(t: torch.Tensor, dim: int) -> torch.Tensor:
        c = t.cumsum(dim)
        n = t.shape[dim]
        left = c.narrow(dim, r, r + 1)
        middle = c.narrow(dim, 2 * r + 1, n - 2 * r - 1) - c.narrow(dim, 0, n - 2 * r - 1)
        right = c.narrow(dim, n - 1, 1) - c.narrow(dim, n - 2 * r - 1, r)
        return torch.cat([left, middle, right], dim)

    return along(along(x, -2), -1)


def guided_cumsum(guide: torch.Tensor, p: torch.Tensor, r: int, eps: float) -> torch.Tensor:
    """A colour-guide guided filter with cumsum box means (normalize border), written as people do."""
    n, c, h, w = guide.shape
    count = _box_sum_cumsum(torch.ones(1, 1, h, w, dtype=guide.dtype), r)

    def mean(t: torch.Tensor) -> torch.Tensor:
        return _box_sum_cumsum(t, r) / count

    mi, mp = mean(guide), mean(p)
    cov = torch.stack([mean(guide[:, i : i + 1] * p) - mi[:, i : i + 1] * mp for i in range(c)], 1)
    var = torch.stack(
        [
            torch.cat(
                [
                    mean(guide[:, i : i + 1] * guide[:, j : j + 1]) - mi[:, i : i + 1] * mi[:, j : j + 1]
                    for j in range(c)
                ],
                1,
            )
            for i in range(c)
        ],
        1,
    )
    m = var + eps * torch.eye(c, dtype=guide.dtype).view(1, c, c, 1, 1)
    a = torch.linalg.solve(m.permute(0, 3, 4, 1, 2), cov.permute(0, 3, 4, 1, 2)).permute(0, 3, 4, 1, 2)
    b = mp - (a * mi.unsqueeze(2)).sum(1)
    ma = mean(a.flatten(1, 2)).unflatten(1, (c, p.shape[1]))
    return (ma * guide.unsqueeze(2)).sum(1) + mean(b)


def report(info: dict, started: str, settings: dict, results: dict) -> dict:
    """The JSON of a run in the layout of the other benchmarks (peers, torchsat per level, targets)."""

    def records(name: str) -> list[dict]:
        return [
            {"case": mode.replace("_", "+"), "method": name, "timing": results[name][mode]}
            for mode in ("forward", "forward_backward")
        ]

    t = results["torchsat"]
    targets = [
        target(
            f"{peer} / torchsat, {mode.replace('_', '+')} ≥ {limit:g}",
            results[peer][mode].median / t[mode].median,
            limit,
            False,
        )
        for peer, limit in (("kornia", 10.0), ("cumsum", 1.0))
        for mode in ("forward", "forward_backward")
    ]
    level = info.get("simd_default")
    return {
        "benchmark": "bench_guided",
        "started": started,
        "machine": info,
        "settings": settings,
        "max_abs_error_vs_float64": {name: r["max_abs_error"] for name, r in results.items()},
        "peers": records("kornia") + records("cumsum"),
        "levels": {
            level: {"simd": level, "threads": settings["threads"], "timings": records("torchsat"), "targets": targets}
        },
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--size", type=int, default=2048, help="image side (default 2048)")
    parser.add_argument("--radius", type=int, default=8, help="He et al.'s radius (default 8)")
    parser.add_argument("--threads", type=int, default=2, help="thread count (default 2)")
    parser.add_argument("--repeats", type=int, default=5, help="max timed calls per method and mode")
    parser.add_argument("--max-seconds", type=float, default=20.0, help="time budget per method and mode")
    parser.add_argument("--json", metavar="PATH", help="write the results as JSON")
    args = parser.parse_args(argv)
    import kornia

    info = machine_info(threads=args.threads)
    started = dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    g = torch.Generator().manual_seed(0)
    s, r, eps = args.size, args.radius, 1e-2
    guide = torch.rand(1, 3, s, s, generator=g)
    x = torch.rand(1, 3, s, s, generator=g)
    methods = {
        "torchsat": lambda a, b: torchsat.guided_filter(a, b, r, eps),
        "kornia": lambda a, b: kornia.filters.guided_blur(a, b, 2 * r + 1, eps),
        "cumsum": lambda a, b: guided_cumsum(a, b, r, eps),
    }
    rows, results = [], {}
    with num_threads(args.threads):
        ref = torchsat.guided_filter(guide.double(), x.double(), r, eps)
        for name, fn in methods.items():
            out = fn(guide, x)
            # kornia and torchsat use the "reflect" border, the cumsum peer "normalize"
            truth = (
                ref
                if name != "cumsum"
                else torchsat.guided_filter(guide.double(), x.double(), r, eps, border="normalize")
            )
            err = float((out.double() - truth).abs().max())
            del out
            fwd = time_fn(lambda fn=fn: fn(guide, x), repeats=args.repeats, max_total_s=args.max_seconds)
            gi, xi = guide.clone().requires_grad_(), x.clone().requires_grad_()

            def step(fn=fn, gi=gi, xi=xi) -> None:
                fn(gi, xi).sum().backward()
                gi.grad = xi.grad = None

            both = time_fn(step, repeats=args.repeats, max_total_s=args.max_seconds)
            results[name] = {"forward": fwd, "forward_backward": both, "max_abs_error": err}
            rows.append([name, format_time(fwd.median), format_time(both.median), err])
            print(
                f"{name}: forward {format_time(fwd.median)}, forward+backward {format_time(both.median)}",
                file=sys.stderr,
            )
    t = results["torchsat"]
    for name in ("kornia", "cumsum"):
        for mode in ("forward", "forward_backward"):
            rows.append([f"{name} / torchsat, {mode}", results[name][mode].median / t[mode].median, None, None])
    print_table(
        ["method", "forward", "forward + backward", "max |error| vs float64"],
        rows,
        title=f"guided filter, colour guide, 3×{s}² float32, r = {r}, eps = {eps}",
        caption=run_caption(info, info.get("simd_default"), args.threads),
    )
    if args.json:
        write_json(args.json, report(info, started, vars(args), results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
