"""Frame rate of differentiable glossy environment lookups.

A ``--size``² frame of reflection directions (a mirror sphere's normal field filling the frame,
so every pixel is a lookup, with a per-pixel Phong exponent from 10 to 10^4 across the frame)
is looked up in two ``--face-size``² 3-channel dual-paraboloid faces made from a shipped HDR map.
Every frame rebuilds the SATs (the environment is dynamic).

torchsat, measured once per SIMD level asked for with ``--simd`` (forced with
``torchsat._C.set_simd``):

- :func:`torchsat.envmap.render_glossy` (table rebuild + reflection + lookups in one fused CPU
  operator: the default kernel, rows "torchsat forward", the paper's single box and the 3-box
  mixture); forward, and forward + backward with gradients for
  the faces, the normals and the exponents; also ``glossy_lookup`` of directions reflected in
  Python (``envmap.reflect``), as a user looking up their own directions would;
- the SAT rebuild alone (the fused CPU operator with no lookups) and the generic ``box_sample``
  on random boxes over the same table size.

Peers, measured once (they do not use torchsat's SIMD level):

- ``mip-map``: reflect + :func:`torchsat.envmap.mipmap_glossy_lookup` (pyramid rebuilt per
  frame, trilinear lookups at the same footprint; plain torch);
- ``brute force``: :func:`torchsat.envmap.brute_force_glossy` over the 1024x512 map, timed on
  ``--brute-pixels`` pixels and scaled to the full frame (marked as scaled);
- ``reflect`` alone and a copy of the output's bytes (memory floor).

A report, never a test: it prints the peers' table once, then one block per SIMD level (its
title names the level) with torchsat's rows, the peers' ratios against them and the issue's
targets, and, for several levels, a table comparing them. Every table's caption and the JSON's
``machine`` record the CPU model, the SIMD levels it supports, the levels used, the thread
count and the torch and torchsat versions.

Flags:
    --quick: a 64² frame, 32² faces, 1 warm-up call, 3 timed calls, 16 brute-force pixels (a
        smoke run; explicit ``--size`` and so on still win).
    --size S: output frame size (default 512).
    --face-size S: face size (default 256).
    --env NAME|PATH: shipped map name or a path (default courtyard).
    --threads N: thread count (default 2).
    --simd LEVEL|all: torchsat SIMD level to measure (scalar, avx2, avx512f), or ``all`` for
        every level this CPU supports (scalar first); default: the level in use. A level the
        CPU lacks is a usage error naming what it supports.
    --repeats N: max timed calls per row (default 20).
    --warmup N: untimed calls per row (default 3).
    --brute-pixels N: pixels timed for brute force (default 256).
    --json PATH: write the results as JSON: ``machine`` (:func:`_common.machine_info`),
        ``settings``, ``peers`` (row name -> ``median_s``, ``timing``, ``scale``) and ``levels``
        (level -> ``simd``, ``threads``, ``results``: torchsat's rows, ``targets``).
    --plot PATH: write a PNG bar chart of ms per frame (one bar per SIMD level and peer).

Example:
    python benchmarks/bench_glossy.py --threads 2 --json out/bench_glossy.json
    python benchmarks/bench_glossy.py --quick --simd all
"""

from __future__ import annotations

import argparse
import datetime as dt
from collections.abc import Callable
from importlib.resources import files
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from _common import (
    add_simd_argument,
    level_title,
    machine_info,
    machine_summary,
    num_threads,
    plot_grouped_bars,
    print_compare,
    print_table,
    resolve_simd,
    run_caption,
    simd,
    time_fn,
    write_json,
)

import torchsat
from torchsat import envmap as E
from torchsat.io import read_image

QUICK = {"size": 64, "face_size": 32, "repeats": 3, "warmup": 1, "brute_pixels": 16}
DEFAULTS = {"size": 512, "face_size": 256, "repeats": 20, "warmup": 3, "brute_pixels": 256}
FWD, FWD_BWD = "torchsat forward", "torchsat forward+backward"
FWD3, FWD_BWD3 = "torchsat forward, 3 boxes", "torchsat forward+backward, 3 boxes"
FWD1, FWD_BWD1 = "torchsat forward, 1 box (paper)", "torchsat forward+backward, 1 box (paper)"


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="64² frame, 32² faces, 3 repeats (a smoke run)")
    p.add_argument("--size", type=int, default=None, help="output frame size (default 512, 64 with --quick)")
    p.add_argument("--face-size", type=int, default=None, help="face size (default 256, 32 with --quick)")
    p.add_argument("--env", default="courtyard", help="shipped map name or a path")
    p.add_argument("--threads", type=int, default=2, help="thread count (default 2)")
    add_simd_argument(p)
    p.add_argument("--repeats", type=int, default=None, help="max timed calls per row (default 20, 3 with --quick)")
    p.add_argument("--warmup", type=int, default=None, help="untimed calls per row (default 3, 1 with --quick)")
    p.add_argument(
        "--brute-pixels", type=int, default=None, help="pixels timed for brute force (default 256, 16 with --quick)"
    )
    p.add_argument("--json", type=Path, default=None, help="write the results as JSON")
    p.add_argument("--plot", type=Path, default=None, help="write a PNG bar chart")
    p.add_argument("--compare", action="store_true", help="also print torch.utils.benchmark's Compare table")
    args = p.parse_args(argv)
    for key, value in (QUICK if args.quick else DEFAULTS).items():
        if getattr(args, key) is None:
            setattr(args, key, value)
    if args.threads < 1:
        p.error(f"argument --threads: expected a count >= 1, got {args.threads}")
    args.levels = resolve_simd(p, args.simd)
    return args


def frame(size: int, dtype: torch.dtype = torch.float32) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Normals (1, S, S, 3) of a sphere filling the frame (clamped to the rim outside), view, exponents."""
    c = (torch.arange(size, dtype=torch.float64) + 0.5) / size * 2 - 1
    y, x = torch.meshgrid(-c, c, indexing="ij")
    r2 = (x * x + y * y).clamp(max=1.0)
    normals = F.normalize(torch.stack([x, y, (1 - r2).sqrt() + 1e-3], -1), dim=-1)[None]
    view = torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64)
    exponent = torch.logspace(1, 4, size, dtype=torch.float64).expand(1, size, size).contiguous()
    return normals.to(dtype), view.to(dtype), exponent.to(dtype)


class Bench:
    """The frame, the faces and the timed callables of one run.

    Args:
        args: parsed command line.
    """

    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.level: str | None = None  # the SIMD level being measured (None: the peers)
        path = Path(args.env) if Path(args.env).suffix else Path(str(files("torchsat") / "data" / f"{args.env}.exr"))
        self.path = path
        self.env = read_image(path)[None, :3]
        self.faces = E.equirect_to_paraboloid(self.env, args.face_size).contiguous()
        self.normals, self.view, self.exponent = frame(args.size)
        self.g_out = torch.randn(1, 3, args.size, args.size, generator=torch.Generator().manual_seed(0))
        self.pixels = args.size * args.size

    def via_reflect(self, lookup: Callable[..., torch.Tensor]) -> Callable[..., torch.Tensor]:
        """Return ``frame_fn(faces, normals, exponent)`` that reflects in Python, then calls ``lookup``."""
        return lambda f, nrm, n: lookup(f, E.reflect(self.view, nrm), n)

    def render(self, boxes: int | None = None, kernel: str = E.DEFAULT_KERNEL) -> Callable[..., torch.Tensor]:
        """Return ``frame_fn(faces, normals, exponent)`` calling the fused ``render_glossy``."""
        return lambda f, nrm, n: E.render_glossy(f, nrm, self.view, n, boxes=boxes, kernel=kernel)

    def fwd(self, frame_fn: Callable[..., torch.Tensor]) -> Callable[[], torch.Tensor]:
        """Return a zero-argument forward call of ``frame_fn`` on the frame."""
        return lambda: frame_fn(self.faces, self.normals, self.exponent)

    def fwd_bwd(self, frame_fn: Callable[..., torch.Tensor]) -> tuple[Callable[[], None], Callable[[], None]]:
        """Return ``(run, zero)``: forward + backward of ``frame_fn``, and the gradient reset to run before it."""
        f = self.faces.clone().requires_grad_()
        nrm = self.normals.clone().requires_grad_()
        n = self.exponent.clone().requires_grad_()

        def run() -> None:
            torch.autograd.backward(frame_fn(f, nrm, n), self.g_out)

        def zero() -> None:
            for t in (f, nrm, n):
                t.grad = None

        return run, zero

    def record(
        self,
        results: dict[str, dict[str, Any]],
        name: str,
        fn: Callable[[], Any],
        setup: Callable[[], Any] | None = None,
        scale: float = 1.0,
        note: str = "",
    ) -> None:
        """Time ``fn`` and store ``median_s``, ``iqr_s`` (both times ``scale``), the timing and ``note``."""
        t = time_fn(fn, warmup=self.args.warmup, repeats=self.args.repeats, setup=setup, max_total_s=20.0,
                    label=f"glossy {self.args.size}² frame", sub_label=name.strip(), description=self.level or "peer")
        results[name] = {
            "median_s": t.median * scale,
            "iqr_s": t.iqr * scale,
            "timing": t,
            "scale": scale,
            "note": note,
        }

    def peers(self) -> dict[str, dict[str, Any]]:
        """Time the rows that do not use torchsat's operators (mip-map, brute force, reflect, copy)."""
        res: dict[str, dict[str, Any]] = {}
        self.record(res, "mip-map forward", self.fwd(self.via_reflect(E.mipmap_glossy_lookup)))
        run, zero = self.fwd_bwd(self.via_reflect(E.mipmap_glossy_lookup))
        self.record(res, "mip-map forward+backward", run, setup=zero)
        k = min(self.args.brute_pixels, self.pixels)
        step = max(1, self.pixels // k)
        r = E.reflect(self.view, self.normals).reshape(1, -1, 3)[:, ::step][:, :k]
        n_k = self.exponent.reshape(1, -1)[:, ::step][:, :k]
        self.record(
            res,
            "brute force forward",
            lambda: E.brute_force_glossy(self.env, r, n_k),
            scale=self.pixels / k,
            note=f" (timed on {k} px, scaled)",
        )
        self.record(res, "  reflect only", lambda: E.reflect(self.view, self.normals))
        out = torch.empty(1, 3, self.args.size, self.args.size)
        self.record(res, "  copy of the output bytes", lambda: out.copy_(self.g_out))
        return res

    def torchsat_rows(self) -> dict[str, dict[str, Any]]:
        """Time torchsat's rows at the SIMD level in force."""
        res: dict[str, dict[str, Any]] = {}
        self.record(res, FWD, self.fwd(self.render()))
        run, zero = self.fwd_bwd(self.render())
        self.record(res, FWD_BWD, run, setup=zero)
        self.record(res, FWD1, self.fwd(self.render(1, "box")))
        run, zero = self.fwd_bwd(self.render(1, "box"))
        self.record(res, FWD_BWD1, run, setup=zero)
        self.record(res, FWD3, self.fwd(self.render(3, "box")))
        run, zero = self.fwd_bwd(self.render(3, "box"))
        self.record(res, FWD_BWD3, run, setup=zero)
        self.record(res, "  torchsat, reflect in Python: forward", self.fwd(self.via_reflect(E.glossy_lookup)))
        run, zero = self.fwd_bwd(self.via_reflect(E.glossy_lookup))
        self.record(res, "  torchsat, reflect in Python: forward+backward", run, setup=zero)
        extent = 1 + E.DEFAULT_MARGIN
        sa = E.lookup._solid_angle(self.args.face_size, extent)
        no_dirs = torch.zeros(1, 0, 3)
        self.record(
            res,
            "  SAT rebuild only (2 faces, 4 ch, float64)",
            lambda: torch.ops.torchsat._glossy_lookup(
                self.faces,
                sa,
                no_dirs,
                no_dirs[..., 0],
                extent,
                E.seam_band(),
                E.MIN_BOX_TEXELS,
                E.MAX_HALF_ANGLE,
                E._common._MIN_DEN,
                [1.0],
                [1.0],
            ),
        )
        table = E.lookup._build_table(self.faces, extent)
        grid = torch.rand(1, 1, self.pixels, 2, dtype=torch.float64) * 2 - 1
        half = torch.rand(1, 1, self.pixels, 2, dtype=torch.float64) * 0.02
        self.record(
            res,
            "  box_sample only (random boxes, the generic op)",
            lambda: torchsat.box_sample(table, grid, half),
        )
        return res


def _row(name: str, r: dict[str, Any]) -> list[Any]:
    sec = r["median_s"]
    return [name + r["note"], 1e3 * sec, 1e3 * r["iqr_s"], 1 / sec]


def report(data: dict[str, Any]) -> None:
    """Print the peers' table once, then one block per SIMD level (and a comparison for several).

    Args:
        data: collected results; each level's ``targets`` are stored into
            ``data["levels"][level]``.
    """
    info, settings, peers = data["machine"], data["settings"], data["peers"]
    threads = settings["threads"]
    n_threads = f"{threads} thread{'s' if threads != 1 else ''}"
    print(f"# bench_glossy — {data['started']}\n")
    print(machine_summary(info))
    print(
        f"frame {settings['size']}x{settings['size']} ({settings['size'] ** 2} lookups), "
        f"faces 2x{settings['face_size']}^2x3, map {data['map']}, warmup {settings['warmup']}, "
        f"repeats {settings['repeats']}\n"
    )
    print_table(
        ["peer", "ms / frame (median)", "IQR ms", "fps"],
        [_row(name, r) for name, r in peers.items()],
        title=f"Peers, {n_threads} (measured once: they do not use torchsat's SIMD level)",
        caption=run_caption(info, None, threads),
    )
    for lvl, block in data["levels"].items():
        res = block["results"]
        caption = run_caption(info, lvl, threads)
        base, base_fb = res[FWD]["median_s"], res[FWD_BWD]["median_s"]
        print(f"## SIMD level {lvl}\n")
        print_table(
            ["torchsat", "ms / frame (median)", "IQR ms", "fps", "time / torchsat forward"],
            [[*_row(name, r), r["median_s"] / base] for name, r in res.items()],
            title=level_title("Glossy lookups, torchsat", lvl, threads),
            caption=caption,
        )
        print_table(
            ["peer", "ms / frame (median)", "peer / torchsat forward", "peer / torchsat forward+backward"],
            [
                [name + r["note"], 1e3 * r["median_s"], r["median_s"] / base, r["median_s"] / base_fb]
                for name, r in peers.items()
            ],
            title=level_title("Peers against torchsat (same run)", lvl, threads),
            caption=caption,
        )
        targets = {
            "forward_fps": 1 / base,
            "forward_fps_target": 200.0,
            "forward_backward_fps": 1 / base_fb,
            "forward_backward_fps_target": 60.0,
        }
        block["targets"] = targets
        print(
            f"targets ({lvl}, {n_threads}): forward >= 200 fps (measured {targets['forward_fps']:.1f}), "
            f"forward+backward >= 60 fps (measured {targets['forward_backward_fps']:.1f})\n"
        )
    levels = list(data["levels"])
    if len(levels) > 1:
        lowest = levels[0]
        names = list(data["levels"][lowest]["results"])
        rows = []
        for name in names:
            med = {lvl: data["levels"][lvl]["results"][name]["median_s"] for lvl in levels}
            rows.append([name] + [1e3 * med[lvl] for lvl in levels] + [med[lowest] / med[lvl] for lvl in levels[1:]])
        print_table(
            ["torchsat"] + [f"ms {lvl}" for lvl in levels] + [f"{lowest} / {lvl}" for lvl in levels[1:]],
            rows,
            title=f"torchsat across SIMD levels, {n_threads} (lowest / level > 1: the level is that much faster)",
            caption=run_caption(info, ", ".join(levels), threads),
        )


def plot(data: dict[str, Any], path: Path) -> None:
    """Save a bar chart of ms per frame: torchsat at each SIMD level, mip-map and brute force.

    Args:
        data: collected results.
        path: PNG file.
    """
    cats = ["forward", "forward+backward", "forward, 3 boxes", "forward+backward, 3 boxes"]
    names = [FWD, FWD_BWD, FWD3, FWD_BWD3]
    series: dict[str, list[float | None]] = {}
    for lvl, block in data["levels"].items():
        series[f"torchsat ({lvl})"] = [1e3 * block["results"][n]["median_s"] for n in names]
    peers = data["peers"]
    series["mip-map"] = [
        1e3 * peers["mip-map forward"]["median_s"],
        1e3 * peers["mip-map forward+backward"]["median_s"],
    ]
    series["mip-map"] += [None, None]
    series["brute force (scaled)"] = [1e3 * peers["brute force forward"]["median_s"], None, None, None]
    s = data["settings"]
    plot_grouped_bars(
        path,
        cats,
        series,
        title=f"Glossy lookups, {s['size']}² frame, {s['threads']} threads, SIMD {', '.join(data['levels'])}",
        ylabel="ms / frame (median)",
    )


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    machine = machine_info(levels=args.levels, threads=args.threads)
    started = dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    settings = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}
    bench = Bench(args)
    data: dict[str, Any] = {
        "benchmark": "bench_glossy",
        "started": started,
        "machine": machine,
        "settings": settings,
        "map": bench.path.name,
        "peers": {},
        "levels": {},
    }
    with num_threads(args.threads):
        data["peers"] = bench.peers()
        for lvl in args.levels:
            with simd(lvl):
                bench.level = lvl
                data["levels"][lvl] = {"simd": lvl, "threads": args.threads, "results": bench.torchsat_rows()}
    report(data)
    if args.compare:
        print_compare("torch.utils.benchmark.Compare (median per call)")
    if args.json is not None:
        print(f"wrote {write_json(args.json, data)}")
    if args.plot is not None:
        plot(data, args.plot)
        print(f"wrote {args.plot}")


if __name__ == "__main__":
    main()
