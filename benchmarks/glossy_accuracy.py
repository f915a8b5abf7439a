"""Accuracy of glossy lookups against brute-force integration of the lobe, and its price in fps.

For each HDR map (the shipped ones in ``torchsat/data`` and, when the checkout sits beside it,
the four of ``../shared/data/hdri``), warps the equirectangular map to two ``--face-size``²
dual-paraboloid faces and compares, for ``--lookups`` uniformly random directions, each lobe
(``--lobes``: Phong at each ``--exponents`` n, GGX and Beckmann at each ``--roughness`` α) and
each kernel choice of :func:`torchsat.envmap.glossy_lookup` (``--methods``: ``box1`` is the
paper's single box, ``box3`` the 3-box mixture, ``tentK`` K fitted concentric tents), with
:func:`torchsat.envmap.brute_force_glossy` of the same lobe on the full-resolution
equirectangular map (float64). With ``--baselines`` (Phong only; slow: the prefiltered levels
take minutes per map on 2 cores) also:

- the mip-map baseline (:func:`torchsat.envmap.mipmap_glossy_lookup`, same faces, same box centre
  and footprint);
- the prefiltered baseline (:func:`torchsat.envmap.prefilter_glossy` +
  :func:`~torchsat.envmap.prefiltered_glossy_lookup`: the faces filtered by the exact lobe at six
  fixed exponents, interpolated between them, as nvdiffrec's split sum), with its rebuild time.

Errors are relative: per lookup ``|est - ref|_1 / |ref|_1`` over RGB (median, 95th percentile and
mean over lookups), and ``relL2 = ||est - ref||_2 / ||ref||_2`` over all lookups.

The accuracy-vs-fps table times each method on the frame of ``benchmarks/bench_glossy.py``
(``--fps-size``² pixels of a sphere's normals, per-pixel exponents 10 .. 1e4, faces rebuilt per
frame; forward and forward+backward, ``--threads`` threads) and lists it with its median error
per lobe over the maps and sharpnesses. ``--fps-size 0`` skips it.

A seam table (``--rim-lookups``) measures the jump between the two faces on the rim (``z = ±1e-9``).

Example:
    python benchmarks/glossy_accuracy.py --json out/glossy_accuracy.json
    python benchmarks/glossy_accuracy.py --maps studio --lookups 64 --fps-size 128
"""

from __future__ import annotations

import argparse
import math
import time
from importlib.resources import files
from pathlib import Path

import torch
import torch.nn.functional as F
from _common import machine_info, machine_summary, print_table, progress, time_fn, write_json

from torchsat import envmap as E
from torchsat.io import read_image


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--maps", nargs="+", default=None, help="shipped map names or paths (default: shipped + shared)")
    p.add_argument("--face-size", type=int, default=256)
    p.add_argument("--margin", type=float, default=E.DEFAULT_MARGIN)
    p.add_argument("--lookups", type=int, default=256, help="random directions per map")
    p.add_argument("--rim-lookups", type=int, default=0, help="directions on the seam per map (0: skip)")
    p.add_argument("--lobes", nargs="+", default=list(E.LOBES), choices=E.LOBES)
    p.add_argument("--exponents", type=float, nargs="+", default=[10.0, 100.0, 1000.0, 10000.0])
    p.add_argument("--roughness", type=float, nargs="+", default=[0.05, 0.1, 0.2, 0.4])
    p.add_argument("--methods", nargs="+", default=["box1", "box3", "tent1", "tent2", "tent3"])
    p.add_argument("--baselines", action="store_true", help="also the mip-map and prefiltered baselines (Phong)")
    p.add_argument(
        "--rule-k",
        type=float,
        nargs="*",
        default=None,
        help="also sweep the one-box rule a = sqrt(k / (n + 2)) over these k (Phong; the default rule is k = 3)",
    )
    p.add_argument("--supersample", type=int, default=1, help="brute-force sub-texels per texel and axis")
    p.add_argument("--fps-size", type=int, default=512, help="frame size of the fps table (0: skip)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", type=Path, default=None, help="write the results here")
    return p.parse_args()


def method_args(name: str) -> dict:
    """``box1`` -> ``kernel="box", boxes=1`` (and so on)."""
    kernel, k = name.rstrip("0123456789"), name[len(name.rstrip("0123456789")) :]
    if kernel not in E.KERNELS or k not in ("1", "2", "3"):
        raise SystemExit(f"unknown method {name!r}: expected box1..box3 or tent1..tent3")
    return {"kernel": kernel, "boxes": int(k)}


SHARED_HDRI = Path(__file__).resolve().parents[2] / "shared" / "data" / "hdri"


def default_maps() -> list[str]:
    return ["studio", "courtyard"] + [str(p) for p in sorted(SHARED_HDRI.glob("*.exr"))]


def load(name: str) -> torch.Tensor:
    path = Path(name)
    if not path.suffix:
        path = Path(str(files("torchsat") / "data" / f"{name}.exr"))
    return read_image(path, dtype=torch.float64)[None, :3]


def errors(est: torch.Tensor, ref: torch.Tensor) -> dict[str, float]:
    per = (est - ref).abs().sum(1) / ref.abs().sum(1)
    return {
        "median": float(per.median()),
        "p95": float(per.quantile(0.95)),
        "mean": float(per.mean()),
        "relL2": float((est - ref).norm() / ref.norm()),
    }


def sharpness(lobe: str, value: float) -> dict:
    return {"exponent": value} if lobe == "phong" else {"lobe": lobe, "roughness": value}


def fps_rows(args: argparse.Namespace, env: torch.Tensor) -> list[list]:
    """Forward and forward+backward fps of each method on the bench_glossy frame."""
    from bench_glossy import frame

    faces = E.equirect_to_paraboloid(env.float(), args.face_size).contiguous()
    normals, view, expo = frame(args.fps_size)
    g = torch.randn(1, 3, args.fps_size, args.fps_size, generator=torch.Generator().manual_seed(0))
    rows = []
    for m in args.methods:
        kw = method_args(m)
        fwd = time_fn(lambda kw=kw: E.render_glossy(faces, normals, view, expo, **kw), warmup=1, repeats=5)
        leaves = [t.clone().requires_grad_() for t in (faces, normals, expo)]

        def fb(kw=kw, leaves=leaves) -> None:
            torch.autograd.backward(E.render_glossy(leaves[0], leaves[1], view, leaves[2], **kw), g)

        def zero(leaves=leaves) -> None:
            for t in leaves:
                t.grad = None

        both = time_fn(fb, warmup=1, repeats=5, setup=zero)
        rows.append([m, 1 / fwd.median, 1 / both.median])
    return rows


def main() -> None:
    args = parse_args()
    torch.set_num_threads(args.threads)
    print(machine_summary(machine_info(threads=args.threads)))
    print()
    gen = torch.Generator().manual_seed(args.seed)
    results: dict = {
        "machine": machine_info(threads=args.threads),
        "args": vars(args) | {"json": str(args.json)},
        "maps": {},
    }
    rows, base_rows, seam_rows, cost_rows, rule_rows = [], [], [], [], []
    med: dict = {}  # (lobe, method) -> medians over maps and sharpnesses
    first_env = None
    for name in args.maps or default_maps():
        env = load(name)
        first_env = env if first_env is None else first_env
        # shipped maps by name; others by folder/stem (../shared has maps of the same names)
        name = name if not Path(name).suffix else f"{Path(name).parent.name}/{Path(name).stem}"
        t0 = time.perf_counter()
        faces = E.equirect_to_paraboloid(env, args.face_size, margin=args.margin, supersample=4)
        warp_s = time.perf_counter() - t0
        entry: dict = {"warp_s": warp_s, "by_lobe": {}, "seam": {}}
        pre = None
        if args.baselines and "phong" in args.lobes:
            t0 = time.perf_counter()
            pre = E.prefilter_glossy(faces, margin=args.margin)
            entry["prefilter_s"] = time.perf_counter() - t0
            cost_rows.append([name, warp_s, entry["prefilter_s"]])
        dirs = F.normalize(torch.randn(1, args.lookups, 3, dtype=torch.float64, generator=gen), dim=-1)
        for lobe in args.lobes:
            values = args.exponents if lobe == "phong" else args.roughness
            for v in progress(values, desc=f"{name} {lobe}"):
                sharp = sharpness(lobe, v)
                t0 = time.perf_counter()
                ref = E.brute_force_glossy(env, dirs, supersample=args.supersample, **sharp)
                res = {"brute_force_s": time.perf_counter() - t0}
                row = [name, lobe, f"{v:g}"]
                for m in args.methods:
                    e = errors(E.glossy_lookup(faces, dirs, margin=args.margin, **sharp, **method_args(m)), ref)
                    res[m] = e
                    row += [e["median"], e["p95"]]
                    med.setdefault((lobe, m), []).append(e["median"])
                rows.append(row)
                if pre is not None and lobe == "phong":
                    mip = errors(E.mipmap_glossy_lookup(faces, dirs, v, margin=args.margin), ref)
                    pref = errors(E.prefiltered_glossy_lookup(pre, dirs, v), ref)
                    res |= {"mipmap": mip, "prefiltered": pref}
                    base_rows.append([name, f"{v:g}", mip["median"], mip["p95"], pref["median"], pref["p95"]])
                for k in args.rule_k or [] if lobe == "phong" else []:
                    # a = sqrt(k / (n + 2)) is the default rule with the exponent n' = 3 (n + 2) / k - 2
                    est = E.glossy_lookup(faces, dirs, 3 * (v + 2) / k - 2, margin=args.margin, kernel="box")
                    e = errors(est, ref)
                    res.setdefault("rule_k", {})[str(k)] = e
                    rule_rows.append([name, f"{v:g}", f"{k:g}", e["median"], e["mean"], e["relL2"]])
                entry["by_lobe"].setdefault(lobe, {})[str(v)] = res
                if args.rim_lookups and lobe == "phong":
                    phi = torch.rand(args.rim_lookups, dtype=torch.float64, generator=gen) * 2 * math.pi
                    rim = torch.stack([phi.cos(), phi.sin(), torch.zeros_like(phi)], -1)[None]
                    rim_ref = E.brute_force_glossy(env, rim, v, supersample=args.supersample)
                    above, below = rim.clone(), rim.clone()
                    above[..., 2], below[..., 2] = 1e-9, -1e-9
                    a = E.glossy_lookup(faces, above, v, margin=args.margin)
                    b = E.glossy_lookup(faces, below, v, margin=args.margin)
                    jump = float(((a - b).abs().sum(1) / rim_ref.abs().sum(1)).max())
                    entry["seam"][str(v)] = {"jump_max": jump, "rim": errors(0.5 * (a + b), rim_ref)}
                    seam_rows.append([name, f"{v:g}", jump, entry["seam"][str(v)]["rim"]["median"]])
        results["maps"][name] = entry

    heads = ["map", "lobe", "n or α"]
    for m in args.methods:
        heads += [f"{m} median", f"{m} p95"]
    print_table(
        heads,
        rows,
        title=f"Relative error vs brute force ({args.lookups} random directions, faces 2x{args.face_size}^2, "
        f"margin {args.margin}; boxK / tentK = glossy_lookup(kernel=..., boxes=K); p95 = 95th percentile)",
    )
    if base_rows:
        print_table(
            ["map", "n", "mip median", "mip p95", "prefiltered median", "prefiltered p95"],
            base_rows,
            title="Baselines (Phong), same directions",
        )
        print_table(["map", "warp to faces s", "prefilter 6 levels s"], cost_rows, title="Rebuild costs per frame")
    if seam_rows:
        print_table(
            ["map", "n", "max jump", "rim median"],
            seam_rows,
            title=f"Seam (z = ±1e-9, {args.rim_lookups} rim directions, default kernel): jump across it",
        )
    if rule_rows:
        print_table(["map", "n", "k", "median", "mean", "relL2"], rule_rows, title="One-box rule a = sqrt(k / (n + 2))")
    if args.fps_size and first_env is not None:
        fps = fps_rows(args, first_env)
        results["fps"] = {r[0]: {"forward_fps": r[1], "forward_backward_fps": r[2]} for r in fps}
        table = []
        for m, f, fb in fps:
            table.append([m, f, fb] + [float(torch.tensor(med[(lobe, m)]).median()) for lobe in args.lobes])
        print_table(
            ["method", "fwd fps", "fwd+bwd fps"] + [f"{lobe} median of medians" for lobe in args.lobes],
            table,
            title=f"Accuracy vs fps ({args.fps_size}^2 frame, faces 2x{args.face_size}^2 rebuilt per frame, "
            f"{args.threads} threads; medians over the maps and sharpnesses above)",
        )
    if args.json is not None:
        print(f"wrote {write_json(args.json, results)}")


if __name__ == "__main__":
    main()
