"""Tests for the strip-local-table path of ``torchsat.box_filter`` against the image-sized-table path.

On CPU ``box_filter`` takes the strip-local tables by default when the largest radius is <= 128,
the default table dtype is used (no ``table_dtype=``, no ``offset=``) and the input is finite;
``torchsat._C.set_local_tables(False)`` forces the image-sized table (the old path) and returns
the previous setting. Every test here runs the same call on both paths and compares:

- forward values over all borders, degenerate and odd shapes, several column strips (W > 512) and
  row bands (H > 512), batches, channel groups (C = 1..5), every radius form (number, pair,
  per-pixel shared or per channel, per channel), radii 0, tiny, half-integer (kinks), fractional
  and larger than the image (boxes wrapping several times), in float64 and float32;
- image and radius gradients in float64, plus ``gradcheck`` of the local path itself;
- determinism (bitwise equal reruns, 1 vs 2 threads);
- float16 / bfloat16 inputs, non-finite inputs (fall back to the old path) and radii > 128 (old path).

Tolerances. The old path reads a float64 summed-area table of the whole (border-extended) plane,
so its box values carry rounding of order ``eps64 * T``, T the magnitude of that table
(``(H + 2R + 2) * (W + 2R + 2) * max|x|``): about 1e-12 on a 37x53 image, 3e-11 on 300x700.
Forward comparisons in float64 therefore allow ``rtol = 1e-12`` plus ``4 * eps64 * T``.
Gradients: ``1e-9 * max|reference|`` plus ``1e-10`` (times the square root of the number of pixels
a broadcast radius serves, for its summed rounding noise).

Tiny radii (``test_radius_gradient_tiny_radii``): for 0 < r << 0.5 the exact radius gradient is
0 and both paths give rounding noise of order ``eps64 * T / r``; the local path's must be of the
same order as the table path's (it once grew like 1/r^2, from box lengths computed in two
coordinate frames).
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable, Iterator
from typing import Any

import pytest
import torch
from _util import assert_deterministic
from torch.autograd import gradcheck

import torchsat

BORDERS = ("zeros", "normalize", "replicate", "reflect", "symmetric", "circular")
EPS64 = 2.0**-52
F32_ATOL = 1e-6
GRAD_RTOL, GRAD_ATOL = 1e-9, 1e-10
TINY = 0.05  # random fractional radii in the gradient tests stay above this


@contextlib.contextmanager
def local_tables(enabled: bool) -> Iterator[None]:
    """Run the body with the strip-local tables enabled or disabled; restore the previous setting."""
    prev = torchsat._C.set_local_tables(enabled)
    try:
        yield
    finally:
        torchsat._C.set_local_tables(prev)


def run_both(fn: Callable[[], Any]) -> tuple[Any, Any]:
    """``fn()`` with the local path (the default) and with the image-sized table: (local, table)."""
    with local_tables(True):
        loc = fn()
    with local_tables(False):
        tab = fn()
    return loc, tab


@pytest.fixture
def both_paths() -> Iterator[Callable[[Callable[[], Any]], tuple[Any, Any]]]:
    """:func:`run_both`, checking that the test leaves the local tables enabled (the default)."""
    yield run_both
    assert torchsat._C.set_local_tables(True) is True, "a test left the local tables disabled"


def shape_id(shape: tuple[int, ...]) -> str:
    return "x".join(map(str, shape))


def mixed_radii(
    shape: tuple[int, ...], gen: torch.Generator, hi: float = 6.0, lo: float = 0.0, floor: float = 0.0
) -> torch.Tensor:
    """float64 radii in [lo, hi]: exact zeros (when lo == 0), 0.2, half-integers (box edges on
    integers: the kinks) and fractional values (those below ``floor`` moved up by ``floor``)."""
    frac = lo + torch.rand(shape, generator=gen, dtype=torch.float64) * (hi - lo)
    frac = torch.where(frac < floor, frac + floor, frac)
    half = torch.randint(math.ceil(lo), max(math.ceil(lo) + 1, int(hi)), shape, generator=gen).double() + 0.5
    half = half.clamp(max=hi)
    u = torch.rand(shape, generator=gen)
    out = torch.where(u < 0.3, half, frac)
    if lo == 0.0:
        out = torch.where(u > 0.9, 0.0, torch.where(u > 0.8, 0.2, out))
    return out


def radii_for(kind: str, shape: tuple[int, int, int, int], gen: torch.Generator, hi: float = 6.0) -> list:
    """A few radius arguments of one form for an (N, C, H, W) input."""
    n, c, h, w = shape
    if kind == "scalar":
        return [0.0, 0.2, 1.5, 2.7, hi + 1.3]
    if kind == "pair":
        return [(0.0, 2.5), (1.5, 0.2), (3.25, 1.7), (0.7, hi + 0.5)]
    if kind == "pixel_shared":  # one map for all channels: channel groups of up to 4
        return [mixed_radii((n, 1, h, w), gen, hi)]
    if kind == "pixel":  # a map per channel
        return [mixed_radii((n, c, h, w), gen, hi)]
    if kind == "channel":
        return [mixed_radii((1, c, 1, 1), gen, hi)]
    if kind == "pair_maps":  # anisotropic, both shared over channels
        return [(mixed_radii((n, 1, h, w), gen, hi), mixed_radii((1, 1, h, w), gen, hi))]
    if kind == "pair_mixed":  # per channel on y, per pixel shared on x: not shared
        return [(mixed_radii((1, c, 1, 1), gen, hi), mixed_radii((n, 1, h, w), gen, hi))]
    raise AssertionError(kind)


def assert_close(a: torch.Tensor, b: torch.Tensor, rtol: float, atol: float, info: str = "") -> None:
    """``torch.testing.assert_close`` (same dtype, NaN == NaN), with a cheap check first."""
    assert a.shape == b.shape and a.dtype == b.dtype, info
    ad, bd = a.double(), b.double()
    same = (ad == bd) | (ad - bd).abs().le(atol + rtol * bd.abs()) | (ad.isnan() & bd.isnan())
    if not bool(same.all()):
        torch.testing.assert_close(a, b, rtol=rtol, atol=atol, equal_nan=True, msg=lambda m: f"{info}\n{m}")


def max_radius(radius: Any) -> float:
    parts = radius if isinstance(radius, tuple) else (radius,)
    return max(float(p.max()) if isinstance(p, torch.Tensor) else float(p) for p in parts)


def assert_forward_matches(x: torch.Tensor, radius: Any, border: str, msg: str = "") -> None:
    """Local vs table forward in float64 (to the table path's rounding) and float32 (1e-6 abs)."""
    h, w = x.shape[-2:]
    rmax = max_radius(radius)
    table = (h + 2 * rmax + 2) * (w + 2 * rmax + 2) * float(x.abs().max())
    for dtype in (torch.float64, torch.float32):
        xd = x.to(dtype)
        loc, tab = run_both(lambda xd=xd: torchsat.box_filter(xd, radius, border=border))
        assert loc.dtype == dtype and loc.shape == x.shape
        info = f"{msg} border={border} shape={tuple(x.shape)} dtype={dtype} radius={radius_desc(radius)}"
        if dtype == torch.float64:
            assert_close(loc, tab, 1e-12, 4 * EPS64 * table, info)
        else:
            assert_close(loc, tab, 0.0, F32_ATOL, info)


def radius_desc(radius: Any) -> str:
    parts = radius if isinstance(radius, tuple) else (radius,)
    return str(tuple(f"map{tuple(p.shape)}" if isinstance(p, torch.Tensor) else p for p in parts))


# ----------------------------------------------------------------------------- the switch


def test_set_local_tables_returns_previous_and_context_restores() -> None:
    assert torchsat._C.set_local_tables(True) is True  # the default
    with local_tables(False):
        assert torchsat._C.set_local_tables(False) is False
    assert torchsat._C.set_local_tables(True) is True
    with pytest.raises(ZeroDivisionError), local_tables(False):
        _ = 1 / 0
    assert torchsat._C.set_local_tables(True) is True


def test_switch_changes_the_path(both_paths, gen: torch.Generator) -> None:
    # The two paths sum in different orders: fractional float64 boxes differ in the last bits.
    x = torch.rand(1, 3, 37, 53, generator=gen, dtype=torch.float64)
    r = mixed_radii((1, 1, 37, 53), gen)
    loc, tab = both_paths(lambda: torchsat.box_filter(x, r, border="reflect"))
    assert not torch.equal(loc, tab)
    torch.testing.assert_close(loc, tab, rtol=1e-12, atol=1e-11)


# ----------------------------------------------------------------------------- forward

FWD_SHAPES = [
    (1, 1, 1, 1),
    (1, 1, 1, 9),
    (1, 2, 9, 1),
    (2, 3, 13, 17),
    (1, 4, 37, 53),
    (2, 5, 8, 300),
    (1, 2, 6, 1100),
    (1, 1, 600, 1),
]
FWD_KINDS = ("scalar", "pair", "pixel_shared", "pixel", "channel", "pair_maps", "pair_mixed")


@pytest.mark.parametrize("kind", FWD_KINDS)
@pytest.mark.parametrize("shape", FWD_SHAPES, ids=shape_id)
@pytest.mark.parametrize("border", BORDERS)
def test_forward_matches_table(
    border: str, shape: tuple[int, ...], kind: str, both_paths, gen: torch.Generator
) -> None:
    x = torch.rand(shape, generator=gen, dtype=torch.float64)
    for radius in radii_for(kind, shape, gen):
        assert_forward_matches(x, radius, border, kind)


@pytest.mark.parametrize(
    "shape,hi",
    [((1, 2, 4, 5), 12.0), ((2, 3, 30, 40), 100.0), ((1, 1, 1, 1), 20.0), ((1, 5, 3, 70), 128.0)],
    ids=["4x5_r12", "30x40_r100", "1x1_r20", "3x70_r128"],
)
@pytest.mark.parametrize("border", BORDERS)
def test_forward_boxes_larger_than_image(
    border: str, shape: tuple[int, ...], hi: float, both_paths, gen: torch.Generator
) -> None:
    # Boxes many times the image: reflect / wrap / replicate extend the image several times over.
    x = torch.rand(shape, generator=gen, dtype=torch.float64)
    n, c, h, w = shape
    radii = [
        hi,
        hi - 0.5,
        (hi, 0.7 * hi),
        (0.2, hi),
        mixed_radii((n, 1, h, w), gen, hi, lo=0.6 * hi),
        mixed_radii((n, c, h, w), gen, hi),
        mixed_radii((1, c, 1, 1), gen, hi, lo=0.5 * hi),
    ]
    for radius in radii:
        assert_forward_matches(x, radius, border, "large radius")


@pytest.mark.parametrize("border", BORDERS)
def test_forward_large_images(border: str, both_paths, gen: torch.Generator) -> None:
    # Several row bands (H > 512) and column strips (W > 512), also with the widest strips (R ~ 100).
    cases = [
        ((1, 3, 700, 300), [2.5, (0.2, 3.7), "pixel_shared:15", "channel:15"]),
        ((1, 3, 300, 700), [(1.5, 0.0), "pixel_shared:15", "pixel:9"]),
        ((1, 1, 300, 1100), [(3.5, 100.3), (100.0, 70.5)]),
    ]
    for shape, radii in cases:
        n, c, h, w = shape
        x = torch.rand(shape, generator=gen, dtype=torch.float64)
        for radius in radii:
            if isinstance(radius, str):
                kind, hi = radius.split(":")
                (radius,) = radii_for(kind, shape, gen, float(hi))
            assert_forward_matches(x, radius, border, "large image")


# ----------------------------------------------------------------------------- gradients

GRAD_SHAPES = [(1, 1, 1, 1), (1, 3, 4, 5), (2, 5, 37, 53), (1, 3, 20, 600), (1, 1, 20, 600)]
GRAD_KINDS = ("scalar", "pixel_shared", "channel", "pixel", "pair_maps")


def grad_radii(kind: str, shape: tuple[int, int, int, int], gen: torch.Generator) -> list[tuple[torch.Tensor, ...]]:
    """Radius tensors as (r,) for an isotropic radius or (ry, rx) for a pair. Random fractional
    radii stay >= 0.05 (see :func:`test_radius_gradient_tiny_radii` for smaller ones)."""
    n, c, h, w = shape

    def m(s: tuple[int, ...], hi: float = 12.0) -> torch.Tensor:
        return mixed_radii(s, gen, hi, floor=TINY)

    if kind == "scalar":
        return [(torch.tensor(v, dtype=torch.float64),) for v in (0.0, 0.2, 1.5, 2.7, 11.3)]
    if kind == "pixel_shared":
        return [(m((n, 1, h, w)),)]
    if kind == "channel":
        return [(m((1, c, 1, 1)),), (m((1, c, 1, 1), 3.0),)]
    if kind == "pixel":
        return [(m((n, c, h, w)),)]
    if kind == "pair_maps":
        return [(m((n, 1, h, w)), m((1, 1, h, w), 5.0))]
    raise AssertionError(kind)


def filter_and_grads(x: torch.Tensor, rs: tuple[torch.Tensor, ...], border: str, g: torch.Tensor) -> tuple:
    x = x.detach().clone().requires_grad_()
    rs = tuple(r.detach().clone().requires_grad_() for r in rs)
    radius = rs[0] if len(rs) == 1 else rs
    out = torchsat.box_filter(x, radius, border=border)
    return (out.detach(), *torch.autograd.grad((out * g).sum(), (x, *rs)))


@pytest.mark.parametrize("kind", GRAD_KINDS)
@pytest.mark.parametrize("shape", GRAD_SHAPES, ids=shape_id)
@pytest.mark.parametrize("border", BORDERS)
def test_gradients_match_table(
    border: str, shape: tuple[int, ...], kind: str, both_paths, gen: torch.Generator
) -> None:
    x = torch.rand(shape, generator=gen, dtype=torch.float64)
    g = torch.rand(shape, generator=gen, dtype=torch.float64) * 2 - 1
    for rs in grad_radii(kind, shape, gen):
        loc, tab = both_paths(lambda rs=rs: filter_and_grads(x, rs, border, g))
        names = ("out", "grad_input", *(("grad_radius",) if len(rs) == 1 else ("grad_ry", "grad_rx")))
        for name, a, b in zip(names, loc, tab):
            info = f"{name}: border={border} shape={shape} kind={kind} radius={radius_desc(rs)}"
            if kind == "scalar":
                info += f" r={[float(r) for r in rs]}"
            # A broadcast radius sums the gradients of all the pixels it serves: their rounding
            # noise (the whole gradient, where r < 0.5) grows like the square root of their count.
            atol = GRAD_ATOL * math.sqrt(x.numel() / a.numel()) + GRAD_RTOL * float(b.abs().max())
            assert_close(a, b, 0.0, atol, info)


@pytest.mark.parametrize("r0", [1e-3, 1e-4, 1e-6, 1e-9], ids=str)
@pytest.mark.parametrize("border", ["zero", "reflect"])
def test_radius_gradient_tiny_radii(border: str, r0: float, both_paths, gen: torch.Generator) -> None:
    # For 0 < r < 0.5 the box lies inside its pixel: the mean is the pixel value and the radius
    # gradient is exactly 0. Both paths give rounding noise; they should agree to the same
    # tolerance as elsewhere.
    shape = (1, 1, 37, 53)
    x = torch.rand(shape, generator=gen, dtype=torch.float64)
    g = torch.rand(shape, generator=gen, dtype=torch.float64) * 2 - 1
    r = torch.full(shape, r0, dtype=torch.float64)
    r[..., ::3] = 7.3  # some larger boxes: a realistic table extent
    loc, tab = both_paths(lambda: filter_and_grads(x, (r,), border, g))
    assert_close(loc[0], tab[0], 1e-12, 1e-11, "out")
    assert_close(loc[1], tab[1], 0.0, GRAD_ATOL + GRAD_RTOL * float(tab[1].abs().max()), "grad_input")
    big = torch.zeros(shape, dtype=torch.bool)
    big[..., ::3] = True
    atol = GRAD_ATOL + GRAD_RTOL * float(tab[2].abs().max())
    assert_close(loc[2][big], tab[2][big], 0.0, atol, f"grad_radius at r=7.3 next to r={r0}")
    # Where r = r0 the gradient is rounding noise of order eps * (table entries) / r on both
    # paths (the box integral and its edge derivatives cancel to O(r) before the division by the
    # area): the local path's noise must be of the same order as the image-sized table's.
    noise_loc, noise_tab = float(loc[2][~big].abs().max()), float(tab[2][~big].abs().max())
    assert noise_loc <= 4.0 * noise_tab + GRAD_ATOL, (r0, noise_loc, noise_tab)
    assert noise_loc <= 1e-12 / r0, (r0, noise_loc)


@pytest.mark.parametrize("border", BORDERS)
def test_gradcheck_local(border: str, gen: torch.Generator) -> None:
    x = torch.rand(1, 3, 6, 7, generator=gen, dtype=torch.float64, requires_grad=True)
    # Radii in [0.6, 3.4], fractional part in [0.1, 0.4] or [0.6, 0.9]: box edges >= 0.1 from integers.
    k = torch.randint(0, 3, (1, 1, 6, 7), generator=gen).double()
    u = torch.rand(1, 1, 6, 7, generator=gen, dtype=torch.float64) * 0.3 + 0.1
    flip = torch.rand(1, 1, 6, 7, generator=gen) < 0.5
    r = (k + torch.where(flip, u + 0.5, u)).clamp(0.6, 3.4).requires_grad_()
    with local_tables(True):
        assert gradcheck(lambda a, b: torchsat.box_filter(a, b, border=border), (x, r))


# ----------------------------------------------------------------------------- determinism


@pytest.mark.usefixtures("restore_threads")
@pytest.mark.parametrize("kind", ["pixel_shared", "pixel"])
def test_determinism(kind: str, gen: torch.Generator) -> None:
    shape = (1, 3, 200, 600)
    x = torch.rand(shape, generator=gen, requires_grad=True)
    r = (radii_for(kind, shape, gen, 10.0)[0].float()).requires_grad_()
    g = torch.rand(shape, generator=gen)

    def run() -> tuple[torch.Tensor, ...]:
        out = torchsat.box_filter(x, r, border="reflect")
        return (out, *torch.autograd.grad((out * g).sum(), (x, r)))

    with local_tables(True):
        assert_deterministic(run)


# ----------------------------------------------------------------------------- half precision

HALF_TOL = {torch.float16: 2.0**-10, torch.bfloat16: 2.0**-7}


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16], ids=str)
@pytest.mark.parametrize("border", ["normalize", "reflect", "wrap"])
def test_half_precision(dtype: torch.dtype, border: str, both_paths, gen: torch.Generator) -> None:
    shape = (2, 3, 19, 300)
    x = torch.rand(shape, generator=gen).to(dtype)
    for radius in [1.5, (0.2, 2.7), *radii_for("pixel_shared", shape, gen), *radii_for("pixel", shape, gen)]:
        if isinstance(radius, torch.Tensor):
            radius = radius.to(dtype)  # the same (rounded) radii for the float32 reference
        radius32 = radius.float() if isinstance(radius, torch.Tensor) else radius
        ref = torchsat.box_filter(x.float(), radius32, border=border)
        loc, tab = both_paths(lambda radius=radius: torchsat.box_filter(x, radius, border=border))
        for out in (loc, tab):
            assert out.dtype == dtype
            # One rounding of the float32 value to the output dtype (half an ulp) plus float32 noise.
            torch.testing.assert_close(out.float(), ref, rtol=HALF_TOL[dtype], atol=1e-6)
    # Backward of half precision takes the old path: it runs and gives finite gradients.
    xg = x.clone().requires_grad_()
    r = mixed_radii((2, 1, 19, 300), gen).to(dtype).requires_grad_()
    gx, gr = torch.autograd.grad(torchsat.box_filter(xg, r, border=border).sum(), (xg, r))
    assert gx.dtype == dtype and gr.dtype == dtype
    assert torch.isfinite(gx).all() and torch.isfinite(gr).all()


# ----------------------------------------------------------------------------- fallbacks


@pytest.mark.parametrize("border", BORDERS)
def test_non_finite_input_falls_back(border: str, both_paths, gen: torch.Generator) -> None:
    h, w = 23, 300
    x = torch.rand(1, 2, h, w, generator=gen, dtype=torch.float64)
    x[0, 0, 5, 7] = float("nan")
    x[0, 0, 15, 200] = float("inf")
    x[0, 1, 11, 150] = float("inf")
    # Dyadic radii: box edges and overlaps are exact, so "covers" is unambiguous.
    dyadic = torch.tensor([0.0, 0.25, 0.75, 1.5, 2.25, 3.0], dtype=torch.float64)
    rmap = dyadic[torch.randint(0, len(dyadic), (1, 1, h, w), generator=gen)]
    for radius in [1.25, (0.0, 2.5), rmap]:
        for dtype in (torch.float64, torch.float32):
            xd = x.to(dtype)
            loc, tab = both_paths(lambda xd=xd, radius=radius: torchsat.box_filter(xd, radius, border=border))
            assert_close(loc, tab, 0.0, 0.0, f"{border} {dtype} {radius_desc(radius)}")
            # NaN where the box covers the NaN, +Inf where it covers only +Inf, finite elsewhere.
            # Coverage: the box mean of the indicator image (>= 1.7e-3 if positive, else ~1e-18 noise).
            cov_nan = torchsat.box_filter(torch.isnan(x).double(), radius, border=border) > 1e-9
            cov_inf = torchsat.box_filter(torch.isposinf(x).double(), radius, border=border) > 1e-9
            assert torch.equal(torch.isnan(loc), cov_nan)
            assert torch.equal(torch.isposinf(loc), cov_inf & ~cov_nan)
            assert torch.equal(torch.isfinite(loc), ~cov_nan & ~cov_inf)
    # Gradients of a non-finite input take the old path as well (the image gradient, which does not
    # depend on the input, may come from the local tables: equal up to the order of the sums).
    g = torch.rand(x.shape, generator=gen, dtype=torch.float64)
    loc, tab = both_paths(lambda: filter_and_grads(x, (rmap,), border, g))
    for name, a, b in zip(("out", "grad_input", "grad_radius"), loc, tab):
        assert_close(a, b, 0.0 if name == "out" else 1e-12, 0.0 if name == "out" else 1e-12, f"{name} {border}")


@pytest.mark.parametrize("border", BORDERS)
def test_radius_above_128_takes_the_table(border: str, both_paths, gen: torch.Generator) -> None:
    x = torch.rand(1, 2, 10, 10, generator=gen, dtype=torch.float64)
    rmap = mixed_radii((1, 1, 10, 10), gen)
    rmap[0, 0, 3, 4] = 200.0  # one large box sends the whole call to the image-sized table
    for radius in [200.0, (0.5, 128.5), rmap]:
        for dtype in (torch.float64, torch.float32):
            xd = x.to(dtype)
            loc, tab = both_paths(lambda xd=xd, radius=radius: torchsat.box_filter(xd, radius, border=border))
            assert torch.equal(loc, tab), (border, dtype, radius_desc(radius))
    g = torch.rand(x.shape, generator=gen, dtype=torch.float64)
    loc, tab = both_paths(lambda: filter_and_grads(x, (rmap,), border, g))
    for a, b in zip(loc, tab):
        assert torch.equal(a, b)


@pytest.mark.parametrize("border", BORDERS)
@pytest.mark.parametrize("kind", ["pixel_shared", "pixel", "pair_maps", "channel"])
def test_float32_radii_read_as_they_are(border: str, kind: str, gen: torch.Generator) -> None:
    """Contiguous float32 radius maps are read without a float64 copy: every output and the image
    gradient equal (bitwise) those of the same values in float64, on the local tables and on the
    image-sized table they fall back to (radius > 128, non-finite input)."""
    shape = (2, 3, 19, 41)
    x = torch.rand(shape, generator=gen, dtype=torch.float64)
    g = torch.rand(shape, generator=gen, dtype=torch.float64) * 2 - 1
    for r64 in radii_for(kind, shape, gen, hi=9.0):
        r64 = r64 if isinstance(r64, tuple) else (r64,)
        r64 = tuple(r.float().double() for r in r64)  # values exact in float32
        r32 = tuple(r.float() for r in r64)
        big = tuple(r.clone() for r in r32)
        big[0].view(-1)[0] = 200.0  # one large box: the image-sized table
        bad = x.clone()
        bad[0, 0, 3, 5] = float("nan")  # non-finite input: the local tables give up at run time
        for xx, a32 in ((x, r32), (x, big), (bad, r32)):
            a64 = tuple(r.double() for r in a32)
            for dt in (torch.float64, torch.float32):
                f32 = filter_and_grads(xx.to(dt), a32, border, g.to(dt))
                f64 = filter_and_grads(xx.to(dt), a64, border, g.to(dt))
                info = f"border={border} kind={kind} dtype={dt} radius={radius_desc(a32)}"
                for a, b in zip(f32[:2], f64[:2]):
                    torch.testing.assert_close(a, b, rtol=0, atol=0, equal_nan=True, msg=info)
                for a, b in zip(f32[2:], f64[2:]):
                    assert a.dtype == torch.float32, info
                    torch.testing.assert_close(a, b.float(), rtol=1e-6, atol=1e-6, equal_nan=True, msg=info)
