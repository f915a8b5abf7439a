"""Benchmark the device-generic operators (the CUDA/MPS/XPU path) on the CPU against the native kernels.

``torch.ops.torchsat._<op>_generic`` is what ``box_filter``, ``box_sample`` and the glossy lookup
run on CUDA, MPS and XPU (ATen ops, csrc/ops/generic/). On the CPU it can be timed next to the
native kernel and the hand-written cumsum+gather box filter of ``bench_box_filter.py``, on the
same inputs:

- ``box_filter``, 2048²×3 float32, per-pixel radius map ``(1, 1, H, W)`` uniform in [0, 31]
  (forward; forward+backward with gradients for the image and the radius map), and a fixed
  r = 31.5 (forward);
- the glossy frame of ``bench_glossy.py``: 512² directions from two 256² 3-channel faces,
  exponents 10 to 10⁴ (forward; forward+backward).

Peak memory: the per-pixel forward runs once per method in a fresh subprocess; "peak extra" is
``VmHWM`` (after resetting it through ``/proc/self/clear_refs``) minus the RSS before the call,
as in ``bench_box_filter.py``, reported as a multiple of the input's bytes.

A report, never a test. Targets (issue 14, CPU, 2 threads): per-pixel forward of the generic
path ≤ 3× the native kernel and ≥ 5× faster than cumsum+gather; peak memory ≤ 4× the input.

Example:
    .venv/bin/python benchmarks/bench_generic.py --json out.json
    .venv/bin/python benchmarks/bench_generic.py --quick
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import format_time, machine_info, machine_summary, num_threads, time_fn, write_json  # noqa: E402
from _peak_memory import status_kib  # noqa: E402
from bench_box_filter import box_filter_cumsum_gather  # noqa: E402

import torchsat  # noqa: E402
from torchsat import envmap as E  # noqa: E402

ops = torch.ops.torchsat
R_MAX = 31.0


def filter_inputs(size: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(1, 3, size, size, generator=g)
    r = torch.rand(1, 1, size, size, generator=g) * R_MAX
    return x, r, torch.randn(1, 3, size, size, generator=g)


def filter_methods(fixed: bool) -> dict[str, Any]:
    """Method -> f(x, r): the native op, its generic twin, cumsum+gather (radius fixed or per pixel)."""
    if fixed:
        r31 = torch.tensor(31.5)
        return {
            "native": lambda x, r: ops.box_filter(x, r31, r31),
            "generic": lambda x, r: ops._box_filter_generic(x, r31, r31),
            "cumsum+gather": lambda x, r: box_filter_cumsum_gather(x, 31.5),
        }
    return {
        "native": lambda x, r: ops.box_filter(x, r, r),
        "generic": lambda x, r: ops._box_filter_generic(x, r, r),
        "cumsum+gather": box_filter_cumsum_gather,
    }


def glossy_inputs(size: int, frame: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    faces = torch.rand(1, 2, 3, size, size, generator=g)
    d = torch.nn.functional.normalize(torch.randn(1, frame * frame, 3, generator=g), dim=-1)
    n = torch.exp(torch.rand(1, frame * frame, generator=g) * 6.9) * 10  # 10 .. 1e4
    return faces, d, n


def glossy_methods(size: int) -> dict[str, Any]:
    extent = 1.0 + E.DEFAULT_MARGIN
    widths, weights = E.BOX_MIXTURES[1]
    sa = E.lookup._solid_angle(size, extent)
    sc = (extent, E.seam_band(E.DEFAULT_MARGIN), E.MIN_BOX_TEXELS, E.MAX_HALF_ANGLE, E._common._MIN_DEN, list(widths),
          list(weights))  # fmt: skip
    return {
        "native": lambda f, d, n: ops._glossy_lookup(f, sa, d, n, *sc)[0],
        "generic": lambda f, d, n: ops._glossy_lookup_generic(f, sa, d, n, *sc)[0],
    }


def timings(size: int, frame: int, face: int, repeats: int, skip_slow: bool) -> list[dict[str, Any]]:
    rows = []
    x, r, gout = filter_inputs(size)
    for case, fixed in (("box_filter per-pixel r∈[0,31]", False), ("box_filter r=31.5", True)):
        for method, f in filter_methods(fixed).items():
            slow = method == "cumsum+gather"
            fwd = time_fn(lambda f=f: f(x, r), repeats=1 if slow else repeats, max_total_s=20)
            row = {"case": case, "method": method, "forward_s": fwd.median, "forward_backward_s": None}
            if not fixed and not (slow and skip_slow):
                xg, rg = x.clone().requires_grad_(), r.clone().requires_grad_()

                def step(f=f, xg=xg, rg=rg) -> None:
                    xg.grad = rg.grad = None
                    f(xg, rg).backward(gout)

                row["forward_backward_s"] = time_fn(step, repeats=1 if slow else repeats, max_total_s=30).median
            rows.append(row)
    faces, d, n = glossy_inputs(face, frame)
    g = torch.randn(1, 3, frame * frame)
    for method, f in glossy_methods(face).items():
        fwd = time_fn(lambda f=f: f(faces, d, n), repeats=repeats, max_total_s=20)
        leaves = [t.clone().requires_grad_() for t in (faces, d, n)]

        def step(f=f, leaves=leaves) -> None:
            torch.autograd.grad(f(*leaves), leaves, g)

        fb = time_fn(step, repeats=repeats, max_total_s=30)
        rows.append({"case": f"glossy frame {frame}² from two {face}² faces", "method": method,
                     "forward_s": fwd.median, "forward_backward_s": fb.median})  # fmt: skip
    return rows


def memory_child(spec: dict[str, Any]) -> dict[str, Any]:
    torch.set_num_threads(spec["threads"])
    f = filter_methods(False)[spec["method"]]
    xs, rs, _ = filter_inputs(64)
    f(xs, rs)  # warm-up: lazy initialisation is not the op's memory
    x, r, _ = filter_inputs(spec["size"])
    Path("/proc/self/clear_refs").write_text("5")
    before = status_kib("VmRSS")
    out = f(x, r)
    peak = status_kib("VmHWM") - before
    del out
    return {"input_bytes": x.numel() * x.element_size(), "peak_extra_kib": peak}


def memory(size: int, threads: int) -> list[dict[str, Any]]:
    rows = []
    for method in ("native", "generic", "cumsum+gather"):
        spec = {"size": size, "method": method, "threads": threads}
        cmd = [sys.executable, __file__, "--memory-child", json.dumps(spec)]
        res = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if res.returncode != 0:
            rows.append({"method": method, "error": res.stderr.strip().splitlines()[-1:]})
            continue
        out = json.loads(res.stdout.strip().splitlines()[-1])
        rows.append({"method": method, **out, "peak_over_input": out["peak_extra_kib"] * 1024 / out["input_bytes"]})
    return rows


def report(data: dict[str, Any]) -> None:
    print(f"\n{machine_summary(data['machine'])}\n")
    print("| case | method | forward | forward+backward | generic / native (fwd) |")
    print("|:--|:--|--:|--:|--:|")
    by = {(r["case"], r["method"]): r for r in data["timings"]}
    for r in data["timings"]:
        nat = by.get((r["case"], "native"))
        ratio = f"{r['forward_s'] / nat['forward_s']:.2f}" if r["method"] == "generic" and nat else ""
        fb = format_time(r["forward_backward_s"]) if r["forward_backward_s"] else "-"
        print(f"| {r['case']} | {r['method']} | {format_time(r['forward_s'])} | {fb} | {ratio} |")
    case = "box_filter per-pixel r∈[0,31]"
    gen, nat, cg = by[(case, "generic")], by[(case, "native")], by[(case, "cumsum+gather")]
    print(f"\nTargets ({case}, forward): generic / native = {gen['forward_s'] / nat['forward_s']:.2f} (≤ 3); "
          f"cumsum+gather / generic = {cg['forward_s'] / gen['forward_s']:.2f} (≥ 5)")  # fmt: skip
    if data.get("memory"):
        print("\n| per-pixel forward, peak extra memory | MiB | × input |")
        print("|:--|--:|--:|")
        for m in data["memory"]:
            if "error" in m:
                print(f"| {m['method']} | error: {m['error']} | |")
            else:
                print(f"| {m['method']} | {m['peak_extra_kib'] / 1024:.0f} | {m['peak_over_input']:.2f} |")


def results_layout(data: dict[str, Any]) -> dict[str, Any]:
    """Add the ``benchmarks/results/`` layout that ``scripts/gen_docs.py`` renders.

    That is ``levels`` -> records with a ``timing``, and the targets; the run's own keys stay.
    """
    level = torchsat.build_config()["simd"]
    records = []
    for r in data["timings"]:
        for mode, key in (("forward", "forward_s"), ("forward+backward", "forward_backward_s")):
            if r[key] is not None:
                records.append({"case": r["case"], "mode": mode, "method": r["method"],
                                "timing": {"median_s": r[key]}})  # fmt: skip
    by = {(r["case"], r["method"]): r["forward_s"] for r in data["timings"]}
    case = "box_filter per-pixel r∈[0,31]"
    targets = [
        {"target": f"{case}, forward: generic / native ≤ 3", "measured": by[(case, "generic")] / by[(case, "native")],
         "met": by[(case, "generic")] / by[(case, "native")] <= 3},
        {"target": f"{case}, forward: cumsum+gather / generic ≥ 5",
         "measured": by[(case, "cumsum+gather")] / by[(case, "generic")],
         "met": by[(case, "cumsum+gather")] / by[(case, "generic")] >= 5},
    ]  # fmt: skip
    for m in data.get("memory", []):
        if m.get("method") == "generic" and "peak_over_input" in m:
            targets.append({"target": "per-pixel forward, generic: peak extra memory ≤ 4× the input",
                            "measured": m["peak_over_input"], "met": m["peak_over_input"] <= 4})  # fmt: skip
    return {**data, "levels": {level: {"timings": records, "targets": targets}}}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="512² image, 128² frame from 64² faces, 2 repeats")
    parser.add_argument("--size", type=int, default=None, help="image side (default 2048)")
    parser.add_argument("--threads", type=int, default=2, help="thread count (default 2)")
    parser.add_argument("--repeats", type=int, default=5, help="max timed calls per method and mode")
    parser.add_argument("--skip-slow", action="store_true", help="no forward+backward for cumsum+gather")
    parser.add_argument("--no-memory", action="store_true", help="skip the peak-memory subprocesses")
    parser.add_argument("--json", metavar="PATH", help="write the results as JSON")
    parser.add_argument("--memory-child", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.memory_child:
        print(json.dumps(memory_child(json.loads(args.memory_child))))
        return 0
    size = args.size or (512 if args.quick else 2048)
    frame, face = (128, 64) if args.quick else (512, 256)
    repeats = 2 if args.quick else args.repeats
    with num_threads(args.threads):
        data: dict[str, Any] = {
            "benchmark": "generic",
            "started": dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
            "machine": machine_info(threads=args.threads),
            "torchsat": torchsat.__version__,
            "settings": {"size": size, "frame": frame, "face": face, "threads": args.threads},
            "timings": timings(size, frame, face, repeats, args.skip_slow),
        }
    data["memory"] = [] if args.no_memory else memory(size, args.threads)
    report(data)
    data = results_layout(data)
    if args.json:
        print(f"wrote {write_json(args.json, data)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
