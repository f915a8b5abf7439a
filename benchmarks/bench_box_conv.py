"""BoxConv2d against four box_filter calls: forward + backward time, and peak memory.

The case of the target: 4 filters per channel on an 8×16×S² float32 input (S = 256), learnable
boxes; the peer is what the same boxes cost as box_filter calls (four per-channel-radius calls,
one per filter, gradients for the image and the radii). Peak memory is the resident-set growth of
a fresh subprocess that runs one forward + backward, reported against the output's size.

Run: ``python benchmarks/bench_box_conv.py [--size 256] [--threads 2]``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

import torch
from _common import format_time, machine_info, num_threads, print_table, run_caption, time_fn

import torchsat
from torchsat.nn import BoxConv2d


def _peak_child(method: str, size: int) -> None:
    """Run one forward + backward of ``method`` and print the resident-set growth in bytes."""

    def hwm() -> int:
        with open("/proc/self/status") as f:
            return next(int(line.split()[1]) * 1024 for line in f if line.startswith("VmHWM"))

    x = torch.rand(8, 16, size, size, requires_grad=True)
    layer = BoxConv2d(16, 4, (size, size))
    radii = [torch.full((16, 1, 1), 4.5, requires_grad=True) for _ in range(4)]
    base = hwm()
    if method == "box_conv":
        layer(x).sum().backward()
    else:
        sum(torchsat.box_filter(x, r, border="zeros").sum() for r in radii).backward()
    print(hwm() - base)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--size", type=int, default=256, help="image side (default 256)")
    parser.add_argument("--threads", type=int, default=2, help="thread count (default 2)")
    parser.add_argument("--repeats", type=int, default=5, help="timed calls per method")
    parser.add_argument("--child", choices=("box_conv", "box_filter"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        _peak_child(args.child, args.size)
        return 0
    info = machine_info(threads=args.threads)
    s = args.size
    g = torch.Generator().manual_seed(0)
    x = torch.rand(8, 16, s, s, generator=g, requires_grad=True)
    layer = BoxConv2d(16, 4, (s, s))
    radii = [torch.full((16, 1, 1), 4.5, requires_grad=True) for _ in range(4)]

    def box_conv() -> None:
        layer(x).sum().backward()

    def box_filters() -> None:
        sum(torchsat.box_filter(x, r, border="zeros").sum() for r in radii).backward()

    out_bytes = 8 * 16 * 4 * s * s * 4
    rows, times = [], {}
    with num_threads(args.threads):
        for name, fn in (("BoxConv2d", box_conv), ("4 x box_filter", box_filters)):
            t = time_fn(fn, repeats=args.repeats)
            times[name] = t.median
            child = "box_conv" if name == "BoxConv2d" else "box_filter"
            cmd = [sys.executable, __file__, "--child", child, "--size", str(s)]
            peak = int(subprocess.run(cmd, capture_output=True, text=True, check=True).stdout.strip())
            rows.append([name, format_time(t.median), peak / out_bytes])
    for row in rows:
        row.insert(2, times[row[0]] / times["4 x box_filter"])
    print_table(
        ["method", "forward + backward", "time / 4 x box_filter", "peak memory / output size"],
        rows,
        title=f"box convolution, 8×16×{s}² float32, 4 filters per channel",
        caption=run_caption(info, info.get("simd_default"), args.threads),
    )
    print(json.dumps({"rows": rows}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
