"""Glossy spheres lit by an HDR environment, filtered with summed-area tables (torchsat.envmap).

Five spheres go from mirror-like to very rough (Beckmann roughness 0.005 to 0.4), and a sixth has
a spatially varying roughness (bands in longitude). The environment (an equirectangular EXR/HDR
file; by default the CC0 map shipped in ``torchsat/data``) is warped once to a dual-paraboloid
map; every frame then rebuilds the tables of both faces and does one lookup per sphere pixel
(``--kernel tent``, the default: fitted separable tents; ``--kernel box``: one box, as in Hensley
et al. 2005). The background is the environment itself.

Writes ``glossy_spheres.exr`` (linear) and ``glossy_spheres.png`` (tone mapped) to ``--out`` and
prints the frame rate of "SAT rebuild + lookups". ``--mipmap`` also renders the same scene with
the mip-map baseline for comparison; ``--compare PATH`` writes a crop of the two roughest spheres
rendered with the paper's single box (left) and the chosen kernel (right), side by side.

Example:
    python examples/glossy_reflections.py                      # out/glossy_spheres.png
    python examples/glossy_reflections.py --env my_map.hdr --width 1024 --height 683
    python examples/glossy_reflections.py --compare out/glossy_box_vs_tent.png
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
from importlib.resources import files
from pathlib import Path

import torch
from tqdm import tqdm

from torchsat import envmap
from torchsat.io import read_image, write_image

DEFAULT_ENV = files("torchsat") / "data" / "courtyard.exr"
ROUGHNESS = (0.005, 0.03, 0.08, 0.18, 0.4)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--env", type=Path, default=None, help="equirectangular .exr/.hdr (default: shipped courtyard.exr)")
    p.add_argument("--width", type=int, default=768, help="output width in pixels (default 768)")
    p.add_argument("--height", type=int, default=512, help="output height in pixels (default 512)")
    p.add_argument("--face-size", type=int, default=256, help="dual-paraboloid face resolution (default 256)")
    p.add_argument("--margin", type=float, default=envmap.DEFAULT_MARGIN, help="face margin beyond the unit disc")
    p.add_argument("--exposure", type=float, default=0.0, help="exposure in stops for the PNG (default 0)")
    p.add_argument("--frames", type=int, default=10, help="timed frames for the frame rate (default 10)")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    p.add_argument("--kernel", default=envmap.DEFAULT_KERNEL, choices=envmap.KERNELS, help="lookup kernel")
    p.add_argument("--boxes", type=int, default=None, choices=(1, 2, 3), help="concentric kernels per lookup")
    p.add_argument("--compare", type=Path, default=None, help="write a box | kernel crop of the rough spheres here")
    p.add_argument("--mipmap", action="store_true", help="also render with the mip-map baseline")
    p.add_argument("--out", type=Path, default=Path("out"), help="output folder (default out/)")
    p.add_argument(
        "--docs", type=Path, default=None, help="also copy the PNG here (e.g. docs/images/glossy_spheres.png)"
    )
    args = p.parse_args(argv)
    for name in ("width", "height", "face_size", "frames"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1")
    return args


def camera_rays(width: int, height: int, vfov_deg: float = 36.0) -> torch.Tensor:
    """Unit view rays (H, W, 3) of a pinhole camera at the origin looking along -z, +y up."""
    tan_half = math.tan(math.radians(vfov_deg) / 2)
    ys = (1 - 2 * (torch.arange(height, dtype=torch.float64) + 0.5) / height) * tan_half
    xs = (2 * (torch.arange(width, dtype=torch.float64) + 0.5) / width - 1) * tan_half * width / height
    d = torch.stack(torch.broadcast_tensors(xs.view(1, -1), ys.view(-1, 1), -torch.ones(height, width)), -1)
    return torch.nn.functional.normalize(d, dim=-1)


def scene(width: int, height: int) -> dict[str, torch.Tensor]:
    """Ray-trace six spheres: per-pixel hit mask, normals, view rays and Phong exponents."""
    rays = camera_rays(width, height)
    centres = torch.tensor(
        [[x, y, -7.0] for y in (1.1, -1.1) for x in (-2.2, 0.0, 2.2)], dtype=torch.float64
    )  # (6, 3): top row left to right, then bottom row
    radius = 1.0
    b = rays @ centres.T  # (H, W, 6)
    disc = b * b - ((centres * centres).sum(-1) - radius**2)
    t = torch.where(disc > 0, b - disc.clamp(min=0).sqrt(), torch.full_like(b, math.inf))
    t_hit, idx = t.min(-1)
    hit = torch.isfinite(t_hit)
    t_hit = torch.where(hit, t_hit, torch.zeros_like(t_hit))
    normals = torch.nn.functional.normalize(rays * t_hit.unsqueeze(-1) - centres[idx], dim=-1)
    alpha = torch.tensor((*ROUGHNESS, 0.0), dtype=torch.float64)[idx]
    # sphere 6: roughness bands in longitude around the sphere's vertical axis, 0.01 to 0.3
    phi = torch.atan2(normals[..., 0], normals[..., 2])
    bands = 0.01 + 0.29 * (0.5 + 0.5 * torch.cos(6 * phi + 2.0 * normals[..., 1]))
    alpha = torch.where(idx == 5, bands, alpha)
    exponent = envmap.roughness_to_exponent(alpha.clamp(min=1e-4), "beckmann")
    return {"hit": hit, "normals": normals, "rays": rays, "exponent": exponent}


def render(
    faces: torch.Tensor,
    env: torch.Tensor,
    sc: dict[str, torch.Tensor],
    margin: float,
    lookup=None,
    boxes: int | None = None,
    kernel: str = envmap.DEFAULT_KERNEL,
) -> torch.Tensor:
    """Render (C, H, W): glossy lookups on sphere pixels, the environment elsewhere."""
    hit = sc["hit"]
    dtype = faces.dtype
    normals = sc["normals"][hit].to(dtype).unsqueeze(0)  # (1, P, 3)
    rays = sc["rays"][hit].to(dtype).unsqueeze(0)
    exponent = sc["exponent"][hit].to(dtype).unsqueeze(0)
    if lookup is None:
        # render_glossy wants an image of normals; pixels on spheres are one long row of it
        spec = envmap.render_glossy(
            faces,
            normals.unsqueeze(1),
            rays.unsqueeze(1),
            exponent.unsqueeze(1),
            margin=margin,
            boxes=boxes,
            kernel=kernel,
        )
        spec = spec[:, :, 0]
    else:
        spec = lookup(faces, envmap.reflect(rays, normals), exponent, margin=margin)
    background = envmap.sample_equirect(env, sc["rays"].to(dtype).unsqueeze(0))[0]  # (C, H, W)
    image = background.clone()
    image[:, hit] = 0.95 * spec[0]  # metal with a 95 % reflectance
    return image


def main(argv: list[str] | None = None) -> dict[str, float]:
    args = parse_args(argv)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    env_path = args.env if args.env is not None else DEFAULT_ENV
    env = read_image(env_path)[None]  # (1, C, H, W) float32
    if env.shape[-1] != 2 * env.shape[-2]:
        raise SystemExit(f"--env must be an equirectangular map with width = 2 x height, got {tuple(env.shape[-2:])}")
    env = env[:, :3]
    faces = envmap.equirect_to_paraboloid(env, args.face_size, margin=args.margin)
    sc = scene(args.width, args.height)
    n_pix = int(sc["hit"].sum())
    print(
        f"environment {env_path} {tuple(env.shape[-2:])}, faces 2x{args.face_size}^2, "
        f"{args.width}x{args.height} image, {n_pix} sphere pixels, {torch.get_num_threads()} threads"
    )

    kw = {"boxes": args.boxes, "kernel": args.kernel}
    image = render(faces, env, sc, args.margin, **kw)
    # the glossy part of a frame: SAT rebuild of both faces + one lookup per sphere pixel
    hit = sc["hit"]
    normals, rays = sc["normals"][hit][None, None], sc["rays"][hit][None, None]
    exponent = sc["exponent"][hit][None, None]
    times, frame_times = [], []
    for _ in tqdm(range(args.frames + 1), desc="frames", leave=False, disable=args.frames < 5):
        t0 = time.perf_counter()
        envmap.render_glossy(faces, normals, rays, exponent, margin=args.margin, **kw)
        t1 = time.perf_counter()
        render(faces, env, sc, args.margin, **kw)
        times.append(t1 - t0)
        frame_times.append(time.perf_counter() - t1)
    # the first of each is a warm-up
    frame_s = statistics.median(times[1:] if len(times) > 1 else times)
    whole_s = statistics.median(frame_times[1:] if len(frame_times) > 1 else frame_times)
    print(f"SAT rebuild + lookups: {1e3 * frame_s:.1f} ms per frame ({1 / frame_s:.1f} fps, median of {args.frames})")
    print(
        f"whole frame with the background and the pixel gathers of this script: {1e3 * whole_s:.1f} ms "
        f"({1 / whole_s:.1f} fps)"
    )

    args.out.mkdir(parents=True, exist_ok=True)
    exr = write_image(args.out / "glossy_spheres.exr", image)
    png = write_image(args.out / "glossy_spheres.png", image, exposure=args.exposure)
    print(f"wrote {exr} and {png}")
    result = {"frame_ms": 1e3 * frame_s, "fps": 1 / frame_s, "sphere_pixels": float(n_pix)}
    if args.docs is not None:
        print(f"wrote {write_image(args.docs, image, exposure=args.exposure)}")
    if args.compare is not None:
        # the bottom row's two rough spheres (roughness 0.18 and 0.4), box on the left
        box = render(faces, env, sc, args.margin, kernel="box", boxes=1)
        h, w = image.shape[-2:]
        rows, cols = slice(int(0.52 * h), int(0.97 * h)), slice(int(0.16 * w), int(0.66 * w))
        gap = torch.ones(image.shape[0], rows.stop - rows.start, 4)
        pair = torch.cat([box[:, rows, cols], gap, image[:, rows, cols]], -1)
        args.compare.parent.mkdir(parents=True, exist_ok=True)
        print(f"wrote {write_image(args.compare, pair, exposure=args.exposure)}")
    if args.mipmap:
        mip = render(faces, env, sc, args.margin, lookup=envmap.mipmap_glossy_lookup)
        print(f"wrote {write_image(args.out / 'glossy_spheres_mipmap.png', mip, exposure=args.exposure)}")
    return result


if __name__ == "__main__":
    main()
