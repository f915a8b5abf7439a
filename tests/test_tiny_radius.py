"""Radii and half sizes in (0, 0.5]: a box inside its pixel is the pixel, with finite gradients.

Below about half a float64 step of the box centre the rounded edges ``c - r`` and ``c + r``
coincide, and a box of length 0 used to give 0 / 0 = NaN in every border and every kernel. The
limit ``r -> 0`` is the pixel itself with zero gradient, and so is every box that stays inside one
cell; these tests check that at every SIMD level, in every kernel (fixed, per-plane and per-pixel
radii, the strip-local and the image-sized tables) and in ``box_sample``.
"""

from __future__ import annotations

import pytest
import torch
from _util import local_tables
from reference import BORDERS, box_filter_ref, box_sample_ref

import torchsat

TINY_RADII = (0.0, 1e-300, 1e-20, 1e-17, 1e-16, 1e-12, 1e-8, 0.25, 0.4999999, 0.5)


def radius_forms(r: float, shape: tuple[int, ...]) -> dict[str, float | torch.Tensor]:
    """The same radius as a number, a per-plane tensor and a per-pixel map."""
    n, c, h, w = shape
    return {
        "fixed": r,
        "per_plane": torch.full((c, 1, 1), r, dtype=torch.float64),
        "per_pixel": torch.full((1, 1, h, w), r, dtype=torch.float64),
    }


@pytest.mark.parametrize("local", [True, False], ids=["local", "table"])
@pytest.mark.parametrize("border", BORDERS)
def test_box_filter_tiny_radius_is_the_pixel(border: str, local: bool, simd_level: str, gen: torch.Generator) -> None:
    shape = (2, 3, 5, 7)
    x = torch.rand(shape, generator=gen, dtype=torch.float64) * 4 - 2
    for r in TINY_RADII:
        for form, radius in radius_forms(r, shape).items():
            with local_tables(local):
                out = torchsat.box_filter(x, radius, border=border)
            assert not out.isnan().any(), (r, form)
            torch.testing.assert_close(out, box_filter_ref(x, r, r, border), rtol=1e-12, atol=1e-12, msg=f"{r} {form}")
            if r < 0.5:  # a box inside the pixel: the pixel itself
                torch.testing.assert_close(out, x, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("local", [True, False], ids=["local", "table"])
@pytest.mark.parametrize("border", BORDERS)
def test_box_filter_tiny_radius_gradients(border: str, local: bool, simd_level: str, gen: torch.Generator) -> None:
    """The analytic limit: d(out)/d(r) = 0 for r < 0.5, and the image gradient is the identity."""
    shape = (1, 2, 4, 6)
    x = torch.rand(shape, generator=gen, dtype=torch.float64)
    g = torch.rand(shape, generator=gen, dtype=torch.float64)
    for r in TINY_RADII[:-1]:
        for form, radius in radius_forms(r, shape).items():
            if form == "fixed":
                continue
            ri = radius.clone().requires_grad_()
            xi = x.clone().requires_grad_()
            with local_tables(local):
                torchsat.box_filter(xi, (ri, ri.clone() * 1.0), border=border).backward(g)
            assert torch.isfinite(ri.grad).all() and torch.equal(ri.grad, torch.zeros_like(ri)), (r, form)
            torch.testing.assert_close(xi.grad, g, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("border", BORDERS)
def test_box_filter_softplus_radius(border: str, simd_level: str, gen: torch.Generator) -> None:
    """A radius learned through softplus reaches 2e-22: finite values and gradients, continuous at 0."""
    x = torch.rand(1, 1, 6, 5, generator=gen, dtype=torch.float64)
    p = torch.tensor([-50.0, -30.0, -10.0, 0.0, 2.0], dtype=torch.float64).view(5, 1, 1, 1).requires_grad_()
    r = torch.nn.functional.softplus(p)
    out = torchsat.box_filter(x.expand(5, 1, 6, 5), r, border=border)
    out.square().sum().backward()
    assert torch.isfinite(out).all() and torch.isfinite(p.grad).all()
    torch.testing.assert_close(out[:3], x.expand(3, 1, 6, 5), rtol=1e-12, atol=1e-12)
    assert torch.equal(p.grad[:3], torch.zeros_like(p.grad[:3]))
    ref = box_filter_ref(x.expand(5, 1, 6, 5), r.detach().expand(5, 1, 6, 5), r.detach().expand(5, 1, 6, 5), border)
    torch.testing.assert_close(out.detach(), ref, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float16, torch.bfloat16])
def test_box_filter_tiny_radius_low_precision(dtype: torch.dtype, gen: torch.Generator) -> None:
    x = torch.rand(1, 2, 5, 6, generator=gen).to(dtype)
    for r in (1e-30, 1e-20, 1e-8):
        for radius in (r, torch.full((1, 1, 5, 6), r), torch.full((1, 1, 5, 6), r, dtype=torch.float64)):
            out = torchsat.box_filter(x, radius)
            assert torch.equal(out, x), r


def cell_centres(n: int, ho: int, wo: int, gen: torch.Generator) -> torch.Tensor:
    """Random grid points at least 0.1 pixel from any cell boundary of a 5 x 7 image."""
    px = (
        torch.randint(0, 7, (n, ho, wo), generator=gen)
        + 0.1
        + 0.8 * torch.rand(n, ho, wo, generator=gen, dtype=torch.float64)
    )
    py = (
        torch.randint(0, 5, (n, ho, wo), generator=gen)
        + 0.1
        + 0.8 * torch.rand(n, ho, wo, generator=gen, dtype=torch.float64)
    )
    return torch.stack([px / 7 * 2 - 1, py / 5 * 2 - 1], -1)


@pytest.mark.parametrize("border", BORDERS)
def test_box_sample_tiny_half_size(border: str, gen: torch.Generator) -> None:
    img = torch.rand(2, 3, 5, 7, generator=gen, dtype=torch.float64)
    table = torchsat.sat(img, dtype=torch.float64)
    grid = cell_centres(2, 3, 4, gen)
    for h in (0.0, 1e-300, 1e-20, 1e-17, 1e-16, 1e-12, 1e-8, 0.01):
        half = torch.full((2, 3, 4, 2), h, dtype=torch.float64, requires_grad=True)
        gi, ti = grid.clone().requires_grad_(), table.clone().requires_grad_()
        out = torchsat.box_sample(ti, gi, half, border=border)
        torch.testing.assert_close(out, box_sample_ref(img, grid, h, border), rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(out, box_sample_ref(img, grid, 0.0, border), rtol=1e-12, atol=1e-12)
        out.sum().backward()
        assert torch.equal(half.grad, torch.zeros_like(half)) and torch.equal(gi.grad, torch.zeros_like(gi)), h
        assert torch.isfinite(ti.grad).all()
        # box_sample_image reads the same boxes from the image
        torch.testing.assert_close(torchsat.box_sample_image(img, grid, half.detach(), border=border), out.detach())


@pytest.mark.parametrize("border", BORDERS)
def test_box_sample_tiny_half_size_on_cell_boundaries(border: str) -> None:
    """Centres exactly on pixel corners: finite values and gradients (the pixel at or after them)."""
    img = torch.arange(12.0, dtype=torch.float64).reshape(1, 1, 3, 4)
    table = torchsat.sat(img, dtype=torch.float64)
    xs = torch.tensor([-1.0, -0.5, 0.0, 0.5, 1.0], dtype=torch.float64)
    ys = torch.tensor([-1.0, -1.0 / 3, 1.0 / 3, 1.0], dtype=torch.float64)
    grid = torch.stack(torch.meshgrid(xs, ys, indexing="xy"), -1).unsqueeze(0).requires_grad_()
    for h in (1e-300, 1e-20, 1e-17):
        half = torch.full(grid.shape, h, dtype=torch.float64, requires_grad=True)
        out = torchsat.box_sample(table, grid, half, border=border)
        assert torch.isfinite(out).all()
        out.sum().backward()
        assert torch.isfinite(half.grad).all() and torch.isfinite(grid.grad).all()
