"""Accuracy of glossy lookups against brute-force integration of the Phong lobe.

For each HDR map (the shipped ones in ``torchsat/data`` and, when the checkout sits beside it,
the four of ``../shared/data/hdri``), warps the equirectangular map to two ``--face-size``²
dual-paraboloid faces and compares, for ``--lookups`` uniformly random directions and each Phong
exponent ``n``, with :func:`torchsat.envmap.brute_force_glossy` on the full-resolution
equirectangular map (float64):

- torchsat's SAT lookup (:func:`torchsat.envmap.glossy_lookup`, one box and box mixtures);
- the mip-map baseline (:func:`torchsat.envmap.mipmap_glossy_lookup`, same faces, same box centre
  and footprint);
- the prefiltered baseline (:func:`torchsat.envmap.prefilter_glossy` +
  :func:`~torchsat.envmap.prefiltered_glossy_lookup`: the faces filtered by the exact lobe at six
  fixed exponents, interpolated between them, as nvdiffrec's split sum), with its rebuild time.

Errors are relative: per lookup ``|est - ref|_1 / |ref|_1`` over RGB (median, 95th percentile and
mean over lookups), and ``relL2 = ||est - ref||_2 / ||ref||_2`` over all lookups.

A second table measures the seam between the two faces: directions on the rim (``z = ±1e-9``),
the jump between the two sides, and the error there against brute force.

Example:
    python benchmarks/glossy_accuracy.py --json out/glossy_accuracy.json
"""

from __future__ import annotations

import argparse
import math
import time
from importlib.resources import files
from pathlib import Path

import torch
import torch.nn.functional as F
from _common import machine_info, machine_summary, print_table, progress, write_json

from torchsat import envmap as E
from torchsat.io import read_image


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--maps", nargs="+", default=None, help="shipped map names or paths (default: shipped + shared)")
    p.add_argument("--face-size", type=int, default=256)
    p.add_argument("--margin", type=float, default=E.DEFAULT_MARGIN)
    p.add_argument("--lookups", type=int, default=256, help="random directions per map")
    p.add_argument("--rim-lookups", type=int, default=128, help="directions on the seam per map (0: skip)")
    p.add_argument("--exponents", type=float, nargs="+", default=[10.0, 100.0, 1000.0, 10000.0])
    p.add_argument("--supersample", type=int, default=1, help="brute-force sub-texels per texel and axis")
    p.add_argument("--boxes", type=int, nargs="+", default=[1, 3], help="torchsat box mixtures to compare")
    p.add_argument(
        "--rule-k",
        type=float,
        nargs="*",
        default=None,
        help="also sweep the box rule a = sqrt(k / (n + 2)) over these k (the default rule is k = 3)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", type=Path, default=None, help="write the results here")
    return p.parse_args()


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


def main() -> None:
    args = parse_args()
    print(machine_summary())
    print()
    gen = torch.Generator().manual_seed(args.seed)
    results: dict = {"machine": machine_info(), "args": vars(args) | {"json": str(args.json)}, "maps": {}}
    rows, seam_rows, rule_rows, cost_rows = [], [], [], []
    for name in args.maps or default_maps():
        env = load(name)
        # shipped maps by name; others by folder/stem (../shared has maps of the same names)
        name = name if not Path(name).suffix else f"{Path(name).parent.name}/{Path(name).stem}"
        t0 = time.perf_counter()
        faces = E.equirect_to_paraboloid(env, args.face_size, margin=args.margin, supersample=4)
        warp_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        pre = E.prefilter_glossy(faces, margin=args.margin)
        prefilter_s = time.perf_counter() - t0
        cost_rows.append([name, warp_s, prefilter_s])
        dirs = F.normalize(torch.randn(1, args.lookups, 3, dtype=torch.float64, generator=gen), dim=-1)
        phi = torch.rand(args.rim_lookups, dtype=torch.float64, generator=gen) * 2 * math.pi
        rim = torch.stack([phi.cos(), phi.sin(), torch.zeros_like(phi)], -1)[None]
        entry = {"warp_s": warp_s, "prefilter_s": prefilter_s, "by_exponent": {}, "seam": {}}
        for n in progress(args.exponents, desc=name):
            t0 = time.perf_counter()
            ref = E.brute_force_glossy(env, dirs, n, supersample=args.supersample)
            brute_s = time.perf_counter() - t0
            mip = errors(E.mipmap_glossy_lookup(faces, dirs, n, margin=args.margin), ref)
            pref = errors(E.prefiltered_glossy_lookup(pre, dirs, n), ref)
            entry["by_exponent"][str(n)] = {"mipmap": mip, "prefiltered": pref, "brute_force_s": brute_s}
            row = [name, f"{n:g}", mip["median"], mip["p95"], pref["median"], pref["p95"]]
            for k in args.boxes:
                sat = errors(E.glossy_lookup(faces, dirs, n, margin=args.margin, boxes=k), ref)
                entry["by_exponent"][str(n)][f"torchsat_{k}box"] = sat
                row += [sat["median"], sat["p95"]]
            rows.append(row)
            if args.rim_lookups:
                rim_ref = E.brute_force_glossy(env, rim, n, supersample=args.supersample)
                above, below = rim.clone(), rim.clone()
                above[..., 2], below[..., 2] = 1e-9, -1e-9
                a = E.glossy_lookup(faces, above, n, margin=args.margin)
                b = E.glossy_lookup(faces, below, n, margin=args.margin)
                ma = E.mipmap_glossy_lookup(faces, above, n, margin=args.margin)
                mb = E.mipmap_glossy_lookup(faces, below, n, margin=args.margin)
                jump = float(((a - b).abs().sum(1) / rim_ref.abs().sum(1)).max())
                mip_jump = float(((ma - mb).abs().sum(1) / rim_ref.abs().sum(1)).max())
                seam = {
                    "torchsat_jump_max": jump,
                    "mipmap_jump_max": mip_jump,
                    "torchsat_rim": errors(0.5 * (a + b), rim_ref),
                    "mipmap_rim": errors(0.5 * (ma + mb), rim_ref),
                }
                entry["seam"][str(n)] = seam
                seam_rows.append(
                    [name, f"{n:g}", jump, mip_jump, seam["torchsat_rim"]["median"], seam["mipmap_rim"]["median"]]
                )
            for k in args.rule_k or []:
                # a = sqrt(k / (n + 2)) is the default rule with the exponent n' = 3 (n + 2) / k - 2
                est = E.glossy_lookup(faces, dirs, 3 * (n + 2) / k - 2, margin=args.margin)
                e = errors(est, ref)
                entry.setdefault("rule_k", {}).setdefault(str(n), {})[str(k)] = e
                rule_rows.append([name, f"{n:g}", f"{k:g}", e["median"], e["mean"], e["relL2"]])
        results["maps"][name] = entry

    heads = ["map", "n", "mip median", "mip p95", "prefiltered median", "prefiltered p95"]
    for k in args.boxes:
        heads += [f"SAT{k} median", f"SAT{k} p95"]
    print_table(
        heads,
        rows,
        title=f"Relative error vs brute force ({args.lookups} random directions, faces 2x{args.face_size}^2, "
        f"margin {args.margin}; SATk = torchsat with k boxes; p95 = 95th percentile)",
    )
    print_table(
        ["map", "warp to faces s", "prefilter 6 levels s"],
        cost_rows,
        title=f"Rebuild costs per frame (faces 2x{args.face_size}^2; torchsat rebuilds its SATs inside each lookup)",
    )
    if seam_rows:
        print_table(
            ["map", "n", "SAT max jump", "mip max jump", "SAT rim median", "mip rim median"],
            seam_rows,
            title=f"Seam (z = ±1e-9, {args.rim_lookups} rim directions): jump across it and error on it",
        )
    if rule_rows:
        print_table(["map", "n", "k", "median", "mean", "relL2"], rule_rows, title="Box rule a = sqrt(k / (n + 2))")
    if args.json is not None:
        print(f"wrote {write_json(args.json, results)}")


if __name__ == "__main__":
    main()
