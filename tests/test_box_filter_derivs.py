"""Tests for ``torchsat::_box_filter_with_derivs``, the forward of a training step with radius maps.

When a radius map that varies over H or W wants a gradient (and the default table is used),
``torchsat.box_filter`` calls ``_box_filter_with_derivs``: the forward also returns
``d(output)/d(radius)`` per element, read from the same table cells as the value, and the backward
multiplies it by the output gradient instead of reading a table again. Everything here compares
that route with the other one (``torch.ops.torchsat.box_filter``, whose backward recomputes the
derivatives), on the strip-local tables and on the image-sized table, and checks the op itself:
the derivatives against unit-grad radius gradients, its fallbacks, opcheck, and bad arguments.
"""

from __future__ import annotations

import math

import pytest
import torch
from _util import capture_calls
from test_box_filter_local import (
    BORDERS,
    GRAD_ATOL,
    GRAD_KINDS,
    GRAD_RTOL,
    GRAD_SHAPES,
    assert_close,
    grad_radii,
    local_tables,
    mixed_radii,
    radius_desc,
    shape_id,
)

import torchsat

OP = torch.ops.torchsat._box_filter_with_derivs.default
BWD = torch.ops.torchsat._box_filter_backward.default


def grads(x: torch.Tensor, rs: tuple[torch.Tensor, ...], border: str, g: torch.Tensor, recompute: bool) -> tuple:
    """(out, grad_input, radius grads...) through the derivatives route or the recompute route."""
    x = x.detach().clone().requires_grad_()
    rs = tuple(r.detach().clone().requires_grad_() for r in rs)
    ry, rx = (rs[0], rs[0]) if len(rs) == 1 else rs
    if recompute:
        out = torch.ops.torchsat.box_filter(x, ry, rx, border)
    else:
        out = torchsat.box_filter(x, rs[0] if len(rs) == 1 else rs, border=border)
    return (out.detach(), *torch.autograd.grad((out * g).sum(), (x, *rs)))


@pytest.mark.parametrize("local", [True, False], ids=["local", "table"])
@pytest.mark.parametrize("kind", GRAD_KINDS)
@pytest.mark.parametrize("shape", GRAD_SHAPES, ids=shape_id)
@pytest.mark.parametrize("border", BORDERS)
def test_routes_agree(border: str, shape: tuple[int, ...], kind: str, local: bool, gen: torch.Generator) -> None:
    x = torch.rand(shape, generator=gen, dtype=torch.float64)
    g = torch.rand(shape, generator=gen, dtype=torch.float64) * 2 - 1
    for rs in grad_radii(kind, shape, gen):
        with local_tables(local):
            a_all = grads(x, rs, border, g, recompute=False)
            b_all = grads(x, rs, border, g, recompute=True)
        names = ("out", "grad_input", *(("grad_radius",) if len(rs) == 1 else ("grad_ry", "grad_rx")))
        for name, a, b in zip(names, a_all, b_all):
            info = f"{name}: border={border} shape={shape} kind={kind} radius={radius_desc(rs)}"
            atol = GRAD_ATOL * math.sqrt(x.numel() / a.numel()) + GRAD_RTOL * float(b.abs().max())
            assert_close(a, b, 0.0, atol, info)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("border", BORDERS)
def test_derivs_are_unit_grad_radius_gradients(border: str, dtype: torch.dtype, gen: torch.Generator) -> None:
    # Half-integer radii put box edges on pixel edges (the one-sided derivatives at the kinks of
    # reflect), 0 has no gradient, and the widths straddle the image size.
    x = torch.rand(2, 3, 19, 23, generator=gen, dtype=dtype)
    ry = mixed_radii((2, 1, 19, 23), gen, 30.0).to(dtype)
    rx = mixed_radii((1, 3, 19, 23), gen, 30.0).to(dtype)
    for rs in [(ry, rx), (ry, None)]:
        out, dy, dx = OP(x, rs[0], rs[1], border)
        rx_ = rs[0] if rs[1] is None else rs[1]
        ref = torch.ops.torchsat.box_filter(x, rs[0], rx_, border)
        assert out.dtype == dtype and dy.dtype == dtype
        # the same table cells, combined in another order: float64 rounding of the table's size
        assert_close(out, ref, 1e-6 if dtype == torch.float32 else 1e-12, 1e-7 if dtype == torch.float32 else 1e-11)
        # the radius gradients of a unit grad with a radius per element: nothing is summed
        fy, fx = rs[0].expand(x.shape).contiguous(), rx_.expand(x.shape).contiguous()
        _, gy, gx = BWD(torch.ones_like(x), x, fy, fx, border, [False, True, True])
        # float64: table rounding (boxes up to 61 pixels wide, wrapping), as in test_box_filter_local
        tol = (1e-5, 1e-6) if dtype == torch.float32 else (GRAD_RTOL, GRAD_ATOL)
        if rs[1] is None:
            assert dx.numel() == 0
            assert_close(dy, (gy.double() + gx.double()).to(dtype), *tol, "isotropic: dV/dry + dV/drx")
        else:
            assert_close(dy, gy, *tol, "dV/dry")
            assert_close(dx, gx, *tol, "dV/drx")


@pytest.mark.parametrize("case", ["per_plane", "radius_above_128", "non_finite", "float16", "bfloat16", "empty", "1x1"])
def test_fallbacks(case: str, gen: torch.Generator) -> None:
    """Inputs the local derivative kernel does not take give the same results another way."""
    shape, dtype = (1, 2, 9, 11), torch.float64
    if case in ("float16", "bfloat16"):
        dtype = getattr(torch, case)
    if case == "empty":
        shape = (1, 2, 0, 11)
    if case == "1x1":
        shape = (1, 2, 1, 1)
    x = torch.rand(shape, generator=gen).to(dtype)
    r = mixed_radii((1, 1, *shape[2:]), gen, 4.0) if shape[2] > 0 else torch.zeros(1, 1, *shape[2:])
    if case == "per_plane":
        r = torch.tensor([[[[1.7]], [[2.5]]]], dtype=torch.float64)
    if case == "radius_above_128":
        r[0, 0, 3, 4] = 140.25
    if case == "non_finite":
        x[0, 1, 4, 5] = float("nan")
    out, dy, dx = OP(x, r, None, "reflect")
    assert out.shape == dy.shape == x.shape and dx.numel() == 0
    assert dy.dtype == (torch.float64 if dtype == torch.float64 else torch.float32)
    # (a plane radius reads its boxes per pixel here: the same cells, another order of the sums)
    assert_close(out, torch.ops.torchsat.box_filter(x, r, r, "reflect"), 1e-12, 1e-12, case)
    if x.numel() == 0:
        return
    fr = r.expand(shape).contiguous()
    _, gy, gx = BWD(torch.ones(shape, dtype=dtype), x, fr, fr, "reflect", [False, True, True])
    assert_close(dy, (gy.double() + gx.double()).to(dy.dtype), 1e-5, 1e-6, case)


def test_functional_picks_the_route(gen: torch.Generator) -> None:
    x = torch.rand(1, 2, 6, 7, generator=gen, requires_grad=True)
    rmap = (torch.rand(1, 1, 6, 7, generator=gen) * 3).requires_grad_()

    def called(fn) -> bool:
        return bool(capture_calls(OP, fn))

    assert called(lambda: torchsat.box_filter(x, rmap))
    assert called(lambda: torchsat.box_filter(x, (rmap, 1.5)))
    with torch.no_grad():
        assert not called(lambda: torchsat.box_filter(x, rmap))
    assert not called(lambda: torchsat.box_filter(x, rmap.detach()))  # no radius gradient wanted
    per_plane = torch.tensor([[[[1.2]], [[0.7]]]], requires_grad=True)
    assert not called(lambda: torchsat.box_filter(x, per_plane))  # the backward handles a plane radius well
    assert not called(lambda: torchsat.box_filter(x, rmap, table_dtype=torch.float32))
    assert not called(lambda: torchsat.box_filter(x, rmap, value_offset="mean"))


def test_opcheck(gen: torch.Generator) -> None:
    shape = (1, 2, 5, 6)

    def r(req: bool, s: tuple[int, ...] = shape) -> torch.Tensor:
        return (torch.rand(s, generator=gen, dtype=torch.float64) * 3).requires_grad_(req)

    def x(req: bool, dtype: torch.dtype = torch.float64) -> torch.Tensor:
        return torch.rand(shape, generator=gen, dtype=dtype).requires_grad_(req)

    samples = [
        (x(True), r(True), None, "normalize"),
        (x(False), r(True), r(False), "zero"),
        (x(True), r(True), r(True, (2, 1, 1)), "reflect"),
        (x(True, torch.float32), r(True).float(), None, "wrap"),
    ]
    for args in samples:
        torch.library.opcheck(OP, args)
    # the backward op as the derivatives route calls it
    xg, rg = x(True), r(True)
    out = torchsat.box_filter(xg, rg, border="replicate")
    calls = capture_calls(BWD, lambda: torch.autograd.grad(out.sum(), (xg, rg)))
    assert calls and calls[0][0][6] is not None  # deriv_y
    for args, kwargs in calls:
        torch.library.opcheck(BWD, args, kwargs)


def test_compile_matches_eager(gen: torch.Generator) -> None:
    torch._dynamo.reset()

    def f(x: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
        return torchsat.box_filter(x * 2.0, r + 0.25, border="wrap")

    x = torch.rand(2, 3, 9, 10, generator=gen, requires_grad=True)
    r = (torch.rand(2, 1, 9, 10, generator=gen) * 3).requires_grad_()
    g = torch.rand(2, 3, 9, 10, generator=gen)
    eager = f(x, r)
    eg = torch.autograd.grad((eager * g).sum(), (x, r))
    compiled = torch.compile(f, fullgraph=True)(x, r)
    cg = torch.autograd.grad((compiled * g).sum(), (x, r))
    torch.testing.assert_close(compiled, eager)
    for a, b in zip(cg, eg):
        torch.testing.assert_close(a, b)


def test_bad_derivs() -> None:
    x = torch.rand(1, 1, 4, 5)
    r = torch.full((1, 1, 4, 5), 1.5)
    g = torch.ones_like(x)
    d = torch.ones_like(x)
    with pytest.raises(RuntimeError, match="deriv_y of the grad shape"):
        BWD(g, None, r, r, "zero", [False, True, False], deriv_y=d[..., :4], deriv_x=None)
    with pytest.raises(RuntimeError, match="deriv_x for the radius_x gradient"):
        BWD(g, None, r, r, "zero", [False, True, True], deriv_y=d)
    with pytest.raises(RuntimeError, match="deriv_y with deriv_x"):
        BWD(g, None, r, r, "zero", [False, False, True], deriv_x=d)
    with pytest.raises(RuntimeError, match="border"):
        OP(x, r, None, "mirror")
    with pytest.raises(RuntimeError, match="radius_y"):
        OP(x, -r, None, "zero")
