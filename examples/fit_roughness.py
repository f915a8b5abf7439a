"""Inverse rendering: recover a roughness map by gradient descent through torchsat's glossy lookups.

A metal sphere with a spatially varying Beckmann roughness (a texture in the sphere's own
latitude-longitude coordinates) is rendered from ``--views`` directions (the sphere turns about
its vertical axis) under an HDR environment, with an orthographic camera looking along ``-z``.
Starting from a constant roughness, Adam fits the roughness texture so that the renders match the
targets (loss: mean squared error of ``log(1 + radiance)``). Every step rebuilds the SATs of the
environment and differentiates through the box lookups (w.r.t. the per-pixel exponent, and with
``--fit-env`` also w.r.t. the environment faces, which then start from a blurred copy).

Writes ``fit_roughness_{target,before,after}.png`` to ``--out`` and a summary figure (renders on
top, roughness maps below: target, start, fit) to ``--figure``.

Example:
    python examples/fit_roughness.py                    # out/fit_roughness_*.png
    python examples/fit_roughness.py --steps 300 --fit-env
"""

from __future__ import annotations

import argparse
import math
import time
from importlib.resources import files
from pathlib import Path

import torch
import torch.nn.functional as F
from tqdm import tqdm

from torchsat import envmap
from torchsat.io import read_image, write_image

DEFAULT_ENV = files("torchsat") / "data" / "courtyard.exr"
ALPHA_MIN, ALPHA_MAX = 0.02, 0.6


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--env", type=Path, default=None, help="equirectangular .exr/.hdr (default courtyard)")
    p.add_argument("--size", type=int, default=128, help="render size in pixels (default 128)")
    p.add_argument("--views", type=int, default=3, help="number of views of the sphere (default 3)")
    p.add_argument("--face-size", type=int, default=128, help="dual-paraboloid face size (default 128)")
    p.add_argument("--texture", type=int, default=16, help="roughness texture height (width 2x, default 16)")
    p.add_argument("--steps", type=int, default=150, help="optimisation steps (default 150)")
    p.add_argument("--lr", type=float, default=0.1, help="Adam learning rate (default 0.1)")
    p.add_argument("--fit-env", action="store_true", help="also fit the environment (starts blurred)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--out", type=Path, default=Path("out"), help="output folder (default out/)")
    p.add_argument("--figure", type=Path, default=None, help="summary figure (default OUT/fit_roughness.png)")
    args = p.parse_args(argv)
    for name in ("size", "views", "face_size", "texture", "steps"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1")
    return args


def true_roughness(height: int) -> torch.Tensor:
    """Ground-truth roughness texture (1, 1, H, 2H): smooth blobs between 0.03 and 0.45."""
    d = envmap.equirect_directions(height, dtype=torch.float64)
    x, y, z = d.unbind(-1)
    pattern = 0.5 + 0.5 * torch.sin(3 * torch.atan2(x, -z)) * torch.cos(2.5 * y)
    return (0.03 + 0.42 * pattern)[None, None].float()


def sphere_views(size: int, views: int) -> dict[str, torch.Tensor]:
    """Normals (world and object frame) of a unit sphere seen orthographically from ``views`` angles."""
    c = (torch.arange(size) + 0.5) / size * 2 - 1
    y, x = torch.meshgrid(-c, c, indexing="ij")
    r2 = x * x + y * y
    mask = r2 < 0.98
    n_world = torch.stack([x, y, (1 - r2).clamp(min=0).sqrt()], -1)[mask]  # (P, 3), facing +z
    world, obj = [], []
    for k in range(views):
        a = 2 * math.pi * k / views  # the sphere turned by a about +y
        rot = torch.tensor([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
        world.append(n_world)
        obj.append(n_world @ rot)  # object-frame normal = R^T n
    return {"mask": mask, "world": torch.cat(world)[None], "obj": torch.cat(obj)[None]}


def render(faces: torch.Tensor, alpha_tex: torch.Tensor, sv: dict[str, torch.Tensor]) -> torch.Tensor:
    """Radiance (1, C, views * P) of the sphere pixels of all views."""
    alpha = envmap.sample_equirect(alpha_tex, sv["obj"])[:, 0]  # (1, views * P)
    exponent = envmap.roughness_to_exponent(alpha, "beckmann")
    view = torch.tensor([0.0, 0.0, -1.0]).expand_as(sv["world"])
    return envmap.glossy_lookup(faces, envmap.reflect(view, sv["world"]), exponent)


def to_image(pixels: torch.Tensor, sv: dict[str, torch.Tensor], view: int = 0) -> torch.Tensor:
    mask = sv["mask"]
    p = int(mask.sum())
    img = torch.zeros(pixels.shape[1], *mask.shape)
    img[:, mask] = pixels[0, :, view * p : (view + 1) * p].detach()
    return img


def roughness_image(alpha_tex: torch.Tensor, height: int) -> torch.Tensor:
    """Gray image (3, height, 2 height) of a roughness texture, 0 black to ALPHA_MAX white (linear)."""
    t = F.interpolate(alpha_tex.detach(), size=(height, 2 * height), mode="nearest")[0, 0]
    g = (t / ALPHA_MAX).clamp(0, 1) ** 2.2  # stored linear, so the PNG's sRGB curve shows alpha linearly
    return g.expand(3, -1, -1)


def main(argv: list[str] | None = None) -> dict[str, float]:
    args = parse_args(argv)
    torch.manual_seed(args.seed)
    env = read_image(args.env if args.env is not None else DEFAULT_ENV)[None, :3]
    faces_true = envmap.equirect_to_paraboloid(env, args.face_size)
    sv = sphere_views(args.size, args.views)
    alpha_true = true_roughness(args.texture)
    with torch.no_grad():
        target = render(faces_true, alpha_true, sv)

    # parametrise alpha in (ALPHA_MIN, ALPHA_MAX) through a sigmoid, starting from a constant 0.25
    def alpha_of(logit: torch.Tensor) -> torch.Tensor:
        return ALPHA_MIN + (ALPHA_MAX - ALPHA_MIN) * torch.sigmoid(logit)

    start = math.log((0.25 - ALPHA_MIN) / (ALPHA_MAX - 0.25))
    logit = torch.full_like(alpha_true, start, requires_grad=True)
    params = [logit]
    if args.fit_env:
        blurred = F.avg_pool2d(faces_true.flatten(0, 1), 9, stride=1, padding=4, count_include_pad=False)
        log_faces = blurred.view_as(faces_true).clamp(min=1e-4).log().requires_grad_()
        params.append(log_faces)
    faces_of = (lambda: log_faces.exp()) if args.fit_env else (lambda: faces_true)  # noqa: E731

    def loss_of(pred: torch.Tensor) -> torch.Tensor:
        return F.mse_loss(torch.log1p(pred.clamp(min=0)), torch.log1p(target))

    with torch.no_grad():
        before = render(faces_of(), alpha_of(logit), sv)
    opt = torch.optim.Adam(params, lr=args.lr)
    print(
        f"fitting a {args.texture}x{2 * args.texture} roughness texture from {args.views} views of "
        f"{int(sv['mask'].sum())} pixels, faces 2x{args.face_size}^2"
        + (" (and the environment)" if args.fit_env else "")
    )
    losses = []
    t0 = time.perf_counter()
    every = max(1, args.steps // 10)
    bar = tqdm(range(args.steps), desc="fit", leave=False, disable=args.steps < 20)
    for step in bar:
        opt.zero_grad(set_to_none=True)
        loss = loss_of(render(faces_of(), alpha_of(logit), sv))
        loss.backward()
        opt.step()
        losses.append(loss.item())
        if step % every == 0 or step == args.steps - 1:
            tqdm.write(f"step {step:4d}  loss {losses[-1]:.3e}")
    elapsed = time.perf_counter() - t0
    with torch.no_grad():
        after = render(faces_of(), alpha_of(logit), sv)
        final_loss = float(loss_of(after))
    # texels that some pixel reads, for the error report
    probe = torch.zeros_like(alpha_true, requires_grad=True)
    envmap.sample_equirect(probe, sv["obj"]).sum().backward()
    seen = probe.grad.abs() > 0
    with torch.no_grad():
        err0 = float((0.25 - alpha_true)[seen].abs().mean())
        err1 = float((alpha_of(logit) - alpha_true)[seen].abs().mean())
    ms = 1e3 * elapsed / args.steps
    print(f"loss {losses[0]:.3e} -> {final_loss:.3e} in {args.steps} steps ({ms:.1f} ms/step)")
    print(f"mean |alpha - alpha_true| over seen texels: {err0:.4f} (start) -> {err1:.4f} (fit)")

    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    for name, px in (("target", target), ("before", before), ("after", after)):
        write_image(out / f"fit_roughness_{name}.png", to_image(px, sv))
    s = args.size
    renders = torch.cat([to_image(px, sv) for px in (target, before, after)], dim=-1)  # (3, s, 3s)
    start_tex = torch.full_like(alpha_true, 0.25)
    maps = torch.cat([roughness_image(a, s // 2) for a in (alpha_true, start_tex, alpha_of(logit))], dim=-1)
    figure = torch.cat([renders, maps], dim=-2)
    fig_path = write_image(args.figure if args.figure is not None else out / "fit_roughness.png", figure)
    print(f"wrote {out}/fit_roughness_{{target,before,after}}.png and {fig_path}")
    return {"loss_start": losses[0], "loss_end": final_loss, "alpha_err_start": err0, "alpha_err_end": err1}


if __name__ == "__main__":
    main()
