"""Frame rate of differentiable glossy environment lookups (issue 4, Targets).

A ``--size``² frame of reflection directions (a mirror sphere's normal field filling the frame,
so every pixel is a lookup, with a per-pixel Phong exponent from 10 to 10^4 across the frame)
is looked up in two ``--face-size``² 3-channel dual-paraboloid faces made from a shipped HDR map.
Every frame rebuilds the SATs (the environment is dynamic). Peers measured in the same run:

- ``torchsat``: :func:`torchsat.envmap.render_glossy` (SAT rebuild + reflection + box lookups in
  one fused CPU operator, one box or the 3-box mixture); forward, and forward + backward with
  gradients for the faces, the normals and the exponents; also ``glossy_lookup`` of directions
  reflected in Python (``envmap.reflect``), as a user looking up their own directions would;
- ``mip-map``: reflect + :func:`torchsat.envmap.mipmap_glossy_lookup` (pyramid rebuilt per
  frame, trilinear lookups at the same footprint);
- ``brute force``: :func:`torchsat.envmap.brute_force_glossy` over the 1024x512 map, timed on
  ``--brute-pixels`` pixels and scaled to the full frame (marked as scaled);
- the SAT rebuild alone (the fused CPU operator with no lookups), ``reflect`` alone, the generic
  ``box_sample`` on random boxes over the same table size, and a copy of the output's bytes
  (memory floor).

Example:
    python benchmarks/bench_glossy.py --threads 2 --json out/bench_glossy.json
"""

from __future__ import annotations

import argparse
from importlib.resources import files
from pathlib import Path

import torch
import torch.nn.functional as F
from _common import machine_info, machine_summary, num_threads, print_table, time_fn, write_json

import torchsat
from torchsat import envmap as E
from torchsat.io import read_image


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--size", type=int, default=512, help="output frame size (default 512)")
    p.add_argument("--face-size", type=int, default=256, help="face size (default 256)")
    p.add_argument("--env", default="courtyard", help="shipped map name or a path")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--brute-pixels", type=int, default=256, help="pixels timed for brute force")
    p.add_argument("--json", type=Path, default=None)
    return p.parse_args()


def frame(size: int, dtype: torch.dtype = torch.float32) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Normals (1, S, S, 3) of a sphere filling the frame (clamped to the rim outside), view, exponents."""
    c = (torch.arange(size, dtype=torch.float64) + 0.5) / size * 2 - 1
    y, x = torch.meshgrid(-c, c, indexing="ij")
    r2 = (x * x + y * y).clamp(max=1.0)
    normals = F.normalize(torch.stack([x, y, (1 - r2).sqrt() + 1e-3], -1), dim=-1)[None]
    view = torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64)
    exponent = torch.logspace(1, 4, size, dtype=torch.float64).expand(1, size, size).contiguous()
    return normals.to(dtype), view.to(dtype), exponent.to(dtype)


def main() -> None:
    args = parse_args()
    path = Path(args.env) if Path(args.env).suffix else Path(str(files("torchsat") / "data" / f"{args.env}.exr"))
    env = read_image(path)[None, :3]
    faces = E.equirect_to_paraboloid(env, args.face_size).contiguous()
    normals, view, exponent = frame(args.size)
    g_out = torch.randn(1, 3, args.size, args.size, generator=torch.Generator().manual_seed(0))
    pixels = args.size * args.size
    rows, results = [], {}

    with num_threads(args.threads):
        print(machine_summary())
        print(f"frame {args.size}x{args.size} ({pixels} lookups), faces 2x{args.face_size}^2x3, map {path.name}\n")

        def via_reflect(lookup):  # noqa: ANN001, ANN202
            return lambda f, nrm, n: lookup(f, E.reflect(view, nrm), n)

        def render(boxes: int = 1):  # noqa: ANN202
            return lambda f, nrm, n: E.render_glossy(f, nrm, view, n, boxes=boxes)

        def fwd(frame_fn):  # noqa: ANN001, ANN202
            return lambda: frame_fn(faces, normals, exponent)

        def fwd_bwd(frame_fn):  # noqa: ANN001, ANN202
            f = faces.clone().requires_grad_()
            nrm = normals.clone().requires_grad_()
            n = exponent.clone().requires_grad_()

            def run() -> None:
                out = frame_fn(f, nrm, n)
                torch.autograd.backward(out, g_out)

            def zero() -> None:
                for t in (f, nrm, n):
                    t.grad = None

            return run, zero

        def record(name: str, fn, setup=None, scale: float = 1.0, note: str = "") -> None:  # noqa: ANN001
            t = time_fn(fn, warmup=args.warmup, repeats=args.repeats, setup=setup, max_total_s=20.0)
            sec = t.median * scale
            results[name] = {"median_s": sec, "timing": t, "scale": scale}
            rows.append([name + note, 1e3 * sec, 1e3 * t.iqr * scale, 1 / sec])

        record("torchsat forward", fwd(render()))
        run, zero = fwd_bwd(render())
        record("torchsat forward+backward", run, setup=zero)
        record("torchsat forward, 3 boxes", fwd(render(3)))
        run, zero = fwd_bwd(render(3))
        record("torchsat forward+backward, 3 boxes", run, setup=zero)
        record("  torchsat, reflect in Python: forward", fwd(via_reflect(E.glossy_lookup)))
        run, zero = fwd_bwd(via_reflect(E.glossy_lookup))
        record("  torchsat, reflect in Python: forward+backward", run, setup=zero)
        record("mip-map forward", fwd(via_reflect(E.mipmap_glossy_lookup)))
        run, zero = fwd_bwd(via_reflect(E.mipmap_glossy_lookup))
        record("mip-map forward+backward", run, setup=zero)
        k = min(args.brute_pixels, pixels)
        r = E.reflect(view, normals).reshape(1, -1, 3)[:, :: max(1, pixels // k)][:, :k]
        n_k = exponent.reshape(1, -1)[:, :: max(1, pixels // k)][:, :k]
        record(
            "brute force forward",
            lambda: E.brute_force_glossy(env, r, n_k),
            scale=pixels / k,
            note=f" (timed on {k} px, scaled)",
        )
        extent = 1 + E.DEFAULT_MARGIN
        sa = E._solid_angle(args.face_size, extent)
        no_dirs = torch.zeros(1, 0, 3)
        record(
            "  SAT rebuild only (2 faces, 4 ch, float64)",
            lambda: torch.ops.torchsat._glossy_lookup(
                faces,
                sa,
                no_dirs,
                no_dirs[..., 0],
                extent,
                E.seam_band(),
                E.MIN_BOX_TEXELS,
                E.MAX_HALF_ANGLE,
                E._MIN_DEN,
                [1.0],
                [1.0],
            ),
        )
        record("  reflect only", lambda: E.reflect(view, normals))
        table = E._build_table(faces, extent)
        grid = torch.rand(1, 1, pixels, 2, dtype=torch.float64) * 2 - 1
        half = torch.rand(1, 1, pixels, 2, dtype=torch.float64) * 0.02
        record("  box_sample only (random boxes, the generic op)", lambda: torchsat.box_sample(table, grid, half))
        out = torch.empty(1, 3, args.size, args.size)
        record("  copy of the output bytes", lambda: out.copy_(g_out))

    base = results["torchsat forward"]["median_s"]
    print_table(
        ["peer", "ms / frame (median)", "IQR ms", "fps", "time / torchsat forward"],
        [[*row, 1e-3 * row[1] / base] for row in rows],
        title=f"Glossy lookups, {args.threads} threads",
    )
    print(
        f"targets: forward >= 200 fps (measured {1 / base:.1f}), forward+backward >= 60 fps "
        f"(measured {1 / results['torchsat forward+backward']['median_s']:.1f})"
    )
    if args.json is not None:
        info = {"machine": machine_info(), "args": vars(args) | {"json": str(args.json)}, "results": results}
        print(f"wrote {write_json(args.json, info)}")


if __name__ == "__main__":
    main()
