"""Tests for ``torchsat.box_filter``, by behaviour, on each of its routes.

``box_filter`` reaches its result by one of several routes: per-plane running sums (radii constant
over a plane), strip-local tables (per-pixel radii <= 128, or larger while their memory stays below
the image-sized tables', finite input, the default table) or an
image-sized float64 table (everything else, or ``torchsat._C.set_local_tables(False)``); with a
radius map that wants a gradient, the forward also returns ``d(output)/d(radius)``
(``_box_filter_with_derivs``) instead of the backward recomputing it. The ``route`` fixture runs a
test once with the strip-local tables allowed and once with the image-sized table forced.

- Values against the float64 brute force (``reference.box_filter_ref``) and
  ``scipy.ndimage.uniform_filter``: borders, shapes (empty, 1x1, odd), dtypes, strides, radius
  forms, r = 0, table options; gradcheck / gradgradcheck; determinism; opcheck, compile, errors.
- Routes agree, strip-local against image-sized table: forward values over all borders,
  degenerate and odd shapes, several column strips (W > 512) and row bands (H > 512), batches,
  channel groups (C = 1..5), every radius form (number, pair, per-pixel shared or per channel, per
  channel), radii 0, tiny, half-integer (kinks), fractional and larger than the image (boxes
  wrapping several times), in float64 and float32; image and radius gradients in float64,
  ``gradcheck`` of the local path; determinism (bitwise equal reruns, 1 vs 2 threads); float16 /
  bfloat16, non-finite inputs (fall back to the image-sized table) and radii > 128 (same).
- Routes agree, derivatives in the forward against recomputation in the backward, on both table
  routes; the derivatives against unit-grad radius gradients; fallbacks, opcheck, compile, bad
  arguments of ``_box_filter_with_derivs``.

Tolerances of the route comparisons. The image-sized table path reads a float64 summed-area table
of the whole (border-extended) plane, so its box values carry rounding of order ``eps64 * T``, T
the magnitude of that table (``(H + 2R + 2) * (W + 2R + 2) * max|x|``): about 1e-12 on a 37x53
image, 3e-11 on 300x700. Forward comparisons in float64 therefore allow ``rtol = 1e-12`` plus
``4 * eps64 * T``. Gradients: ``1e-9 * max|reference|`` plus ``1e-10`` (times the square root of
the number of pixels a broadcast radius serves, for its summed rounding noise).

Tiny radii (``test_radius_gradient_tiny_radii``): for 0 < r << 0.5 the exact radius gradient is
0 and both paths give rounding noise of order ``eps64 * T / r``; the local path's must be of the
same order as the table path's (it once grew like 1/r^2, from box lengths computed in two
coordinate frames).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest
import scipy.ndimage as ndi
import torch
from _util import TOLERANCES, assert_deterministic, capture_calls, local_tables
from reference import BORDERS, box_filter_grad_ref, box_filter_ref
from torch.autograd import gradcheck, gradgradcheck

import torchsat

ERRORS = (RuntimeError, ValueError, TypeError)
FLOAT_DTYPES = (torch.float32, torch.float64, torch.float16, torch.bfloat16)
SCIPY_MODES = {
    "zeros": "constant",
    "replicate": "nearest",
    "reflect": "mirror",
    "symmetric": "reflect",
    "circular": "wrap",
}


ROUTES = {"local": True, "table": False}


@pytest.fixture(params=list(ROUTES))
def route(request: pytest.FixtureRequest) -> Iterator[str]:
    """Run the test with the strip-local tables allowed ("local") or the image-sized table forced ("table")."""
    with local_tables(ROUTES[request.param]):
        yield request.param
    assert torchsat._C.set_local_tables(True) is True, "a test left the local tables disabled"


def fractional_radii(shape: tuple[int, ...], gen: torch.Generator, lo: int = 0, hi: int = 3) -> torch.Tensor:
    """float64 radii k + u, u in [0.1, 0.4] ∪ [0.6, 0.9]: box edges stay >= 0.1 from integers."""
    k = torch.randint(lo, hi, shape, generator=gen).double()
    u = torch.rand(shape, generator=gen, dtype=torch.float64) * 0.3 + 0.1
    flip = torch.rand(shape, generator=gen) < 0.5
    return k + torch.where(flip, u + 0.5, u)


def scipy_box(x: torch.Tensor, ky: int, kx: int, border: str) -> torch.Tensor:
    """(2ky+1) x (2kx+1) box mean of each (H, W) plane, in float64, via scipy."""
    a = x.detach().double().numpy()
    size = (1,) * (a.ndim - 2) + (2 * ky + 1, 2 * kx + 1)
    if border == "normalize":
        num = ndi.uniform_filter(a, size, mode="constant", cval=0.0)
        h, w = a.shape[-2:]
        dy = ndi.uniform_filter1d(np.ones(h), size[-2], mode="constant", cval=0.0)
        dx = ndi.uniform_filter1d(np.ones(w), size[-1], mode="constant", cval=0.0)
        return torch.from_numpy(num / np.outer(dy, dx))
    return torch.from_numpy(ndi.uniform_filter(a, size, mode=SCIPY_MODES[border], cval=0.0))


# ----------------------------------------------------------------------------- values


@pytest.mark.parametrize("border", BORDERS)
def test_per_pixel_fractional_vs_reference(border: str, route: str, gen: torch.Generator) -> None:
    x = torch.rand(2, 3, 9, 11, generator=gen, dtype=torch.float64)
    ry = torch.rand(2, 3, 9, 11, generator=gen, dtype=torch.float64) * 6
    rx = torch.rand(2, 3, 9, 11, generator=gen, dtype=torch.float64) * 6
    out = torchsat.box_filter(x, (ry, rx), border=border)
    assert out.shape == x.shape and out.dtype == torch.float64
    torch.testing.assert_close(out, box_filter_ref(x, ry, rx, border), rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("border", BORDERS)
@pytest.mark.parametrize("radius", [2.3, (1.7, 0.9), (0.25, 3.8)], ids=str)
def test_uniform_fractional_vs_reference(border: str, radius: float | tuple, gen: torch.Generator) -> None:
    x = torch.rand(1, 2, 13, 10, generator=gen, dtype=torch.float64)
    ry, rx = radius if isinstance(radius, tuple) else (radius, radius)
    out = torchsat.box_filter(x, radius, border=border)
    torch.testing.assert_close(out, box_filter_ref(x, ry, rx, border), rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("border", BORDERS)
@pytest.mark.parametrize("k", [(0, 0), (1, 1), (2, 0), (1, 3), (4, 4)], ids=str)
def test_integer_boxes_vs_scipy(border: str, k: tuple[int, int], gen: torch.Generator) -> None:
    x = torch.rand(2, 3, 17, 23, generator=gen, dtype=torch.float64)
    ky, kx = k
    out = torchsat.box_filter(x, (ky + 0.5, kx + 0.5), border=border)
    torch.testing.assert_close(out, scipy_box(x, ky, kx, border), rtol=1e-10, atol=1e-10)
    out32 = torchsat.box_filter(x.float(), (ky + 0.5, kx + 0.5), border=border)
    torch.testing.assert_close(out32.double(), scipy_box(x.float(), ky, kx, border), rtol=0, atol=1e-6)


@pytest.mark.parametrize("border", BORDERS)
def test_boxes_larger_than_image(border: str, route: str, gen: torch.Generator) -> None:
    x = torch.rand(1, 2, 3, 4, generator=gen, dtype=torch.float64)
    # Integer boxes many times the image, against scipy (which extends reflect/wrap repeatedly).
    for ky, kx in [(5, 2), (9, 13), (20, 31)]:
        out = torchsat.box_filter(x, (ky + 0.5, kx + 0.5), border=border)
        torch.testing.assert_close(out, scipy_box(x, ky, kx, border), rtol=1e-10, atol=1e-10)
    # Fractional boxes many times the image, against brute force.
    for ry, rx in [(7.3, 2.2), (10.6, 17.9)]:
        out = torchsat.box_filter(x, (ry, rx), border=border)
        torch.testing.assert_close(out, box_filter_ref(x, ry, rx, border), rtol=1e-10, atol=1e-10)
    ry = torch.rand(1, 2, 3, 4, generator=gen, dtype=torch.float64) * 20
    out = torchsat.box_filter(x, ry, border=border)
    torch.testing.assert_close(out, box_filter_ref(x, ry, ry, border), rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("border", BORDERS)
def test_wide_plane_boxes_on_a_wide_image(border: str, gen: torch.Generator) -> None:
    """Radii constant over the plane on an image wider than a strip: strips of 2048 cells with
    their halo (r = 60), strips widened to 8 r (r = 300: two strips), a strip as wide as the image
    whose halo folds onto it (r = 600, 2000), boxes wider than the image and boxes taller than it
    (the first rows of a band: each image row once, times the rows it stands for), contiguous and
    channels-last."""
    x = torch.rand(1, 2, 13, 4500, generator=gen, dtype=torch.float64)
    for ky, kx in [(3, 60), (10, 300), (6, 600), (20, 2000), (100, 4499)]:
        want = scipy_box(x, ky, kx, border)
        for layout in (x, x.contiguous(memory_format=torch.channels_last)):
            out = torchsat.box_filter(layout, (ky + 0.5, kx + 0.5), border=border)
            torch.testing.assert_close(out, want, rtol=1e-10, atol=1e-10)
    # fractional boxes against the same radii as per-pixel maps (the table routes)
    for ry, rx in [(19.3, 141.7), (52.6, 611.2)]:
        dense = tuple(torch.full((1, 1, 13, 4500), r, dtype=torch.float64) for r in (ry, rx))
        want = torchsat.box_filter(x, dense, border=border)
        torch.testing.assert_close(torchsat.box_filter(x, (ry, rx), border=border), want, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("border", ["replicate", "reflect", "symmetric", "circular"])
def test_plane_boxes_wider_than_the_image_closed_form(border: str, simd_level: str, gen: torch.Generator) -> None:
    """A strip whose halo folds onto the image reads its extended row's prefix sums in closed form
    (the image row's prefix, its mirrored period, linear continuation for replicate) instead of
    summing the extended row: fractional radii from below the image's width to many periods
    beyond it, widths 1 (every border repeats the one column), 2 (reflect's period 2) and odd
    ones, one to five channels contiguous, channels-last (cells of several lanes) and strided
    (every other column of a wider tensor), float64 against the dense reference and float32 at
    its rounding."""
    for h, w in [(5, 1), (4, 2), (3, 3), (6, 7), (2, 29)]:
        for c in (1, 3, 5):
            x = torch.randn(2, c, h, w, generator=gen, dtype=torch.float64)
            for ry, rx in [(0.7, 0.45), (1.3, 2.6), (2.5, w + 0.25), (3.9, 4.1 * w + 0.6), (h * 9.3, w * 23.7)]:
                want = box_filter_ref(x, ry, rx, border)
                case = f"{h}x{w}, C={c}, r=({ry}, {rx})"
                msg = lambda m, case=case: f"{case}: {m}"  # noqa: E731
                strided = torch.empty(2, c, h, 2 * w, dtype=torch.float64)[..., ::2].copy_(x)
                for layout in (x, x.contiguous(memory_format=torch.channels_last), strided):
                    out = torchsat.box_filter(layout, (ry, rx), border=border)
                    torch.testing.assert_close(out, want, rtol=1e-11, atol=1e-11, msg=msg)
                out32 = torchsat.box_filter(x.float(), (ry, rx), border=border)
                torch.testing.assert_close(out32.double(), want, rtol=0, atol=3e-6 * want.abs().max().item())


@pytest.mark.parametrize("border", ["normalize", "zeros"])
def test_plane_boxes_beyond_the_image(border: str, gen: torch.Generator) -> None:
    """A box past both ends of an axis from every pixel sums that whole axis, as the box of the
    axis's size does; normalize divides by the part inside (the per-plane sums clip such radii to
    the image), zeros by the box's own length (the per-plane sums cap its cells): against the
    image-sized tables, the image's mean and its total over the box's area, and the image
    gradient against the per-pixel route's."""
    x = torch.rand(2, 3, 37, 50, generator=gen, dtype=torch.float64)
    per_channel = torch.tensor([40.0, 2.5, 1e7], dtype=torch.float64).view(3, 1, 1)
    for ry, rx in [(1e5, 77.3), (12.5, 50.0), (36.9, 3e12), (per_channel, 60.5)]:
        got = torchsat.box_filter(x, (ry, rx), border=border)
        with local_tables(False):
            want = torchsat.box_filter(x, (ry, rx), border=border)
        torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12, msg=lambda m, r=(ry, rx): f"{r}: {m}")
    r = 1e4
    got = torchsat.box_filter(x.float(), r, border=border)
    mean = x.float().mean((-2, -1), keepdim=True)
    want = mean if border == "normalize" else mean * (37 * 50) / (2 * r) ** 2
    torch.testing.assert_close(got, want.expand_as(got), rtol=2e-7, atol=0.0)
    ops = torch.ops.torchsat
    g = torch.randn(x.shape, generator=gen, dtype=torch.float64)
    r64 = torch.tensor(80.25, dtype=torch.float64)
    plane = ops._box_filter_backward(g, x, r64, r64, border, [True, False, False])[0]
    dense = r64.expand(x.shape).contiguous()
    torch.testing.assert_close(plane, ops._box_filter_backward(g, x, dense, dense, border, [True, False, False])[0])


@pytest.mark.parametrize("border", BORDERS)
@pytest.mark.parametrize("shape", [(1, 1), (1, 9), (9, 1), (2, 7), (5, 13, 6), (2, 3, 2, 5, 4)], ids=str)
def test_shapes(border: str, shape: tuple[int, ...], route: str, gen: torch.Generator) -> None:
    x = torch.rand(shape, generator=gen, dtype=torch.float64)
    r = fractional_radii(shape, gen)
    out = torchsat.box_filter(x, r, border=border)
    assert out.shape == x.shape
    torch.testing.assert_close(out, box_filter_ref(x, r, r, border), rtol=1e-10, atol=1e-10)
    out = torchsat.box_filter(x, (1.5, 0.5), border=border)
    torch.testing.assert_close(out, box_filter_ref(x, 1.5, 0.5, border), rtol=1e-10, atol=1e-10)


def test_large_image(gen: torch.Generator) -> None:
    x = torch.rand(1, 1, 1000, 1031, generator=gen)
    for border in ("normalize", "reflect"):
        out = torchsat.box_filter(x, (3.5, 7.5), border=border)
        torch.testing.assert_close(out.double(), scipy_box(x, 3, 7, border), rtol=0, atol=1e-6)


@pytest.mark.parametrize("shape", [(0, 4, 5), (2, 0, 5), (3, 4, 0)], ids=str)
def test_empty(shape: tuple[int, ...]) -> None:
    x = torch.rand(shape)
    out = torchsat.box_filter(x, 1.5)
    assert out.shape == shape and out.dtype == x.dtype


@pytest.mark.parametrize("dtype", FLOAT_DTYPES, ids=str)
@pytest.mark.parametrize("border", ["normalize", "reflect"])
def test_dtypes(dtype: torch.dtype, border: str, route: str, gen: torch.Generator) -> None:
    x = torch.rand(2, 3, 10, 12, generator=gen).to(dtype)
    r = fractional_radii((1, 3, 10, 12), gen, 0, 4)
    out = torchsat.box_filter(x, r.to(dtype) if dtype != torch.float64 else r, border=border)
    assert out.dtype == dtype and out.shape == x.shape
    # The reference sees the same (rounded) input and radii values.
    rr = r.to(dtype).double()
    rtol, atol = TOLERANCES[dtype]
    torch.testing.assert_close(out.double(), box_filter_ref(x, rr, rr, border), rtol=rtol, atol=atol)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16], ids=str)
def test_half_precision_gradients(dtype: torch.dtype, route: str, gen: torch.Generator) -> None:
    x = torch.rand(1, 2, 6, 7, generator=gen).to(dtype).requires_grad_()
    r = (fractional_radii((1, 2, 6, 7), gen)).to(dtype).requires_grad_()
    g = torch.rand(1, 2, 6, 7, generator=gen).to(dtype)
    gx, gr = torch.autograd.grad((torchsat.box_filter(x, r, border="reflect") * g).sum(), (x, r))
    assert gx.dtype == dtype and gr.dtype == dtype
    x64 = x.detach().double().requires_grad_()
    r64 = r.detach().double().requires_grad_()
    ex, er = torch.autograd.grad((torchsat.box_filter(x64, r64, border="reflect") * g.double()).sum(), (x64, r64))
    rtol, atol = TOLERANCES[dtype]
    torch.testing.assert_close(gx.double(), ex, rtol=rtol, atol=atol)
    torch.testing.assert_close(gr.double(), er, rtol=rtol, atol=4 * atol)


def test_complex_input_rejected() -> None:
    with pytest.raises(ERRORS, match=r"(?i)input"):
        torchsat.box_filter(torch.ones(4, 4, dtype=torch.complex64), 1.5)


@pytest.mark.parametrize("border", ["normalize", "zero", "wrap"])
def test_strides_and_layouts(border: str, route: str, gen: torch.Generator) -> None:
    base = torch.rand(2, 3, 14, 22, generator=gen)
    big_r = torch.rand(2, 3, 50, 50, generator=gen) * 4

    def radius_like(x: torch.Tensor) -> torch.Tensor:
        """A non-contiguous (transposed, strided) radius view of x's shape."""
        h, w = x.shape[-2:]
        return big_r[..., : 2 * w : 2, 1 : h + 1].transpose(-1, -2)[: x.shape[0], : x.shape[1]]

    cases = {
        "slice": base[:, :, 1::2, 3:],
        "transposed": base.transpose(-1, -2),
        "channels_last": base.contiguous(memory_format=torch.channels_last),
        "expanded": base[:1].expand(2, 3, 14, 22),
        "offset": base[1:, 1:, 2:, 5:],
    }
    for name, x in cases.items():
        r = radius_like(x)
        assert not r.is_contiguous()
        out = torchsat.box_filter(x, r, border=border)
        assert out.shape == x.shape, name
        ref = torchsat.box_filter(x.contiguous(), r.contiguous(), border=border)
        torch.testing.assert_close(out, ref, rtol=0, atol=0, msg=name)
        torch.testing.assert_close(out.double(), box_filter_ref(x, r, r, border), rtol=0, atol=1e-6, msg=name)


# ----------------------------------------------------------------------------- radius forms and r -> 0


def test_radius_forms(route: str, gen: torch.Generator) -> None:
    n, c, h, w = 2, 3, 6, 7
    x = torch.rand(n, c, h, w, generator=gen, dtype=torch.float64)
    per_pixel = fractional_radii((n, c, h, w), gen)
    per_image_pixel = fractional_radii((h, w), gen)
    per_channel = fractional_radii((c, 1, 1), gen)
    per_channel4 = fractional_radii((1, c, 1, 1), gen)
    cases = [
        (1.7, 1.7, 1.7),
        ((1.2, 2.6), 1.2, 2.6),
        ([0.8, 1.9], 0.8, 1.9),
        (torch.tensor(1.3, dtype=torch.float64), 1.3, 1.3),
        (per_pixel, per_pixel, per_pixel),
        (per_image_pixel, per_image_pixel, per_image_pixel),
        (per_channel, per_channel, per_channel),
        (per_channel4, per_channel4, per_channel4),
        ((per_channel, per_pixel), per_channel, per_pixel),
        ((2.2, per_image_pixel), 2.2, per_image_pixel),
        ((per_pixel, 0.6), per_pixel, 0.6),
    ]
    for radius, ry, rx in cases:
        out = torchsat.box_filter(x, radius)
        torch.testing.assert_close(out, box_filter_ref(x, ry, rx, "normalize"), rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("border", BORDERS)
def test_radius_zero(border: str, route: str, gen: torch.Generator) -> None:
    x = torch.rand(2, 3, 7, 8, generator=gen, dtype=torch.float64)
    # r = 0 is the pixel containing the centre (the pixel itself): read through the float64
    # table, so float64 is right to table rounding and float32 output is bitwise the input.
    torch.testing.assert_close(torchsat.box_filter(x, 0.0, border=border), x, rtol=0, atol=1e-13)
    torch.testing.assert_close(torchsat.box_filter(x.float(), 0.0, border=border), x.float(), rtol=0, atol=0)
    r0 = torch.zeros(x.shape, dtype=torch.float64)
    torch.testing.assert_close(torchsat.box_filter(x.float(), r0.float(), border=border), x.float(), rtol=0, atol=0)
    # r = 0 on one axis only: a 1-D box along the other.
    for ry, rx in [(0.0, 1.5), (2.3, 0.0)]:
        out = torchsat.box_filter(x, (ry, rx), border=border)
        torch.testing.assert_close(out, box_filter_ref(x, ry, rx, border), rtol=1e-10, atol=1e-10)
    # The limit r -> 0.
    torch.testing.assert_close(torchsat.box_filter(x, 1e-4, border=border), x, rtol=0, atol=1e-6)
    torch.testing.assert_close(torchsat.box_filter(x.float(), 1e-4, border=border), x.float(), rtol=0, atol=1e-4)
    # Per-pixel radii mixing zeros and positive values.
    r = fractional_radii(x.shape, gen) * (torch.rand(x.shape, generator=gen) < 0.5)
    out = torchsat.box_filter(x, r, border=border)
    torch.testing.assert_close(out, box_filter_ref(x, r, r, border), rtol=1e-10, atol=1e-10)


def test_radius_zero_gradient(route: str, gen: torch.Generator) -> None:
    x = torch.rand(1, 2, 5, 6, generator=gen, dtype=torch.float64, requires_grad=True)
    ry = torch.zeros(1, 2, 5, 6, dtype=torch.float64, requires_grad=True)
    rx = torch.full((1, 2, 5, 6), 1.3, dtype=torch.float64, requires_grad=True)
    g = torch.rand(1, 2, 5, 6, generator=gen, dtype=torch.float64)
    gx, gry, grx = torch.autograd.grad((torchsat.box_filter(x, (ry, rx)) * g).sum(), (x, ry, rx))
    assert torch.count_nonzero(gry) == 0
    assert torch.count_nonzero(grx) > 0
    gx0, gr0 = torch.autograd.grad((torchsat.box_filter(x, ry) * g).sum(), (x, ry))
    torch.testing.assert_close(gx0, g, rtol=0, atol=1e-14)
    assert torch.count_nonzero(gr0) == 0


# ----------------------------------------------------------------------------- table_dtype and offset


@pytest.mark.parametrize(
    "kwargs",
    [{"table_dtype": torch.float32}, {"value_offset": 0.5}, {"value_offset": "mean"}, {"table_dtype": torch.float64}],
)
def test_table_options(kwargs: dict, gen: torch.Generator) -> None:
    x = torch.rand(2, 3, 20, 24, generator=gen)
    r = fractional_radii((2, 3, 20, 24), gen, 0, 5).float()
    out = torchsat.box_filter(x, r, **kwargs)
    assert out.dtype == torch.float32
    torch.testing.assert_close(out.double(), box_filter_ref(x, r, r, "normalize"), rtol=0, atol=1e-4)


def test_offset_improves_plain_float32_table(gen: torch.Generator) -> None:
    # A 3x3 box read from a float32 table of a 512^2 image: the signed (offset) table is closer.
    x = torch.rand(1, 1, 512, 512, generator=gen) * 0.2 + 0.4
    ref = scipy_box(x, 1, 1, "normalize")
    err = {}
    for name, kw in {"plain": {}, "half": {"value_offset": 0.5}, "mean": {"value_offset": "mean"}}.items():
        out = torchsat.box_filter(x, 1.5, table_dtype=torch.float32, **kw)
        err[name] = (out.double() - ref).abs().max().item()
    default = (torchsat.box_filter(x, 1.5).double() - ref).abs().max().item()
    assert err["half"] < err["plain"] and err["mean"] < err["plain"], err
    assert default <= 1e-6 < err["plain"], (default, err)


def _check_precision(n: int, ks: tuple[int, ...], gen: torch.Generator) -> None:
    x = torch.rand(1, 1, n, n, generator=gen)
    for k in ks:
        out = torchsat.box_filter(x, k + 0.5)
        ref = scipy_box(x, k, k, "normalize")
        err = (out.double() - ref).abs().max().item()
        assert err <= 1e-6, f"{n}^2, box {2 * k + 1}: max abs error {err:.3g}"


def test_precision_target_float32(gen: torch.Generator) -> None:
    # Default float32 box_filter: max abs error <= 1e-6 vs float64 on a [0, 1] 2048^2 image, for
    # 1x1, 3x3, 31x31, 401x401 and whole-image boxes (the whole image seen from every pixel).
    _check_precision(2048, (0, 1, 15, 200, 2048), gen)


@pytest.mark.slow
def test_precision_target_float32_4096(gen: torch.Generator) -> None:
    _check_precision(4096, (0, 1, 4096), gen)


# ----------------------------------------------------------------------------- gradients


@pytest.mark.parametrize("border", BORDERS)
def test_gradcheck_input_and_radius(border: str, route: str, gen: torch.Generator) -> None:
    x = torch.rand(1, 1, 3, 4, generator=gen, dtype=torch.float64, requires_grad=True)
    ry = fractional_radii((1, 1, 3, 4), gen, 0, 4).requires_grad_()
    rx = fractional_radii((1, 1, 3, 4), gen, 0, 4).requires_grad_()
    assert gradcheck(lambda a, b, c: torchsat.box_filter(a, (b, c), border=border), (x, ry, rx))
    # Isotropic radius tensor (the same tensor on both axes), bigger image: fast mode.
    x = torch.rand(1, 2, 4, 5, generator=gen, dtype=torch.float64, requires_grad=True)
    r = fractional_radii((1, 2, 4, 5), gen, 0, 4).requires_grad_()
    assert gradcheck(lambda a, b: torchsat.box_filter(a, b, border=border), (x, r), fast_mode=True)


def test_gradcheck_broadcast_radius(route: str, gen: torch.Generator) -> None:
    x = torch.rand(2, 2, 4, 3, generator=gen, dtype=torch.float64, requires_grad=True)
    per_channel = fractional_radii((2, 1, 1), gen).requires_grad_()
    per_pixel = fractional_radii((4, 3), gen).requires_grad_()
    assert gradcheck(lambda a, b, c: torchsat.box_filter(a, (b, c), border="reflect"), (x, per_channel, per_pixel))
    assert gradcheck(lambda b: torchsat.box_filter(x.detach(), (b, 1.3)), (per_channel,))


@pytest.mark.parametrize("border", BORDERS)
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_per_plane_image_gradient_matches_the_per_pixel_route(border: str, dtype: torch.dtype, gen) -> None:
    """A radius constant over each plane takes the image gradient from the forward filter of the
    output gradient (the operator's transpose is itself, up to edge or area weights); the same radii
    as dense maps take the adjoint scatter of the per-pixel route. Sub-pixel boxes, boxes wider
    than the image, one-pixel axes, a radius per channel."""
    ops = torch.ops.torchsat
    tol = {"rtol": 1e-12, "atol": 1e-12} if dtype == torch.float64 else {"rtol": 2e-6, "atol": 2e-6}
    for shape in ((2, 3, 7, 9), (1, 1, 1, 6), (1, 2, 5, 1), (1, 1, 40, 33)):
        x = torch.rand(shape, generator=gen, dtype=dtype)
        g = torch.randn(shape, generator=gen, dtype=dtype)
        per_channel = fractional_radii((shape[1], 1, 1), gen, 0, 6)
        for ry, rx in ((0.0, 0.0), (0.3, 1e-20), (2.5, 1.25), (12.7, 3.3), (per_channel, 2.0), (1.6, per_channel)):
            ry_t, rx_t = (torch.as_tensor(r, dtype=torch.float64) for r in (ry, rx))
            got = ops._box_filter_backward(g, x, ry_t, rx_t, border, [True, False, False])[0]
            dense_y, dense_x = (r.expand(shape).contiguous() for r in (ry_t, rx_t))
            want = ops._box_filter_backward(g, x, dense_y, dense_x, border, [True, False, False])[0]
            assert got.dtype == dtype and torch.isfinite(got).all()
            torch.testing.assert_close(got, want, **tol, msg=lambda m, r=(ry, rx), s=shape: f"{s} {r}: {m}")
    # a 5-d output gradient with permuted strides
    x = torch.rand(2, 2, 3, 7, 9, generator=gen, dtype=dtype)
    g = torch.randn(2, 3, 2, 7, 9, generator=gen, dtype=dtype).transpose(1, 2)
    r = torch.tensor(2.3, dtype=torch.float64)
    got = ops._box_filter_backward(g, x, r, r, border, [True, False, False])[0]
    dense = r.expand(x.shape).contiguous()
    want = ops._box_filter_backward(g, x, dense, dense, border, [True, False, False])[0]
    torch.testing.assert_close(got, want, **tol)


@pytest.mark.parametrize("border", ["normalize", "reflect", "zeros"])
def test_expanded_plane_radius_stays_one_value_a_plane(border: str, gen: torch.Generator) -> None:
    """A radius per plane broadcast to the image (stride 0, as autograd and `expand` pass it) is
    converted and checked as the values it was expanded from: neither the forward nor the
    backward makes a float64 map of the image's size (which also sent the backward to the
    per-pixel kernels, several times slower)."""
    x = torch.rand(1, 3, 64, 64, generator=gen, requires_grad=True)
    g = torch.randn(1, 3, 64, 64, generator=gen)
    r = torch.tensor([2.5, 0.75, 9.0], dtype=torch.float64).view(1, 3, 1, 1)
    with torch.profiler.profile(profile_memory=True) as prof:
        torchsat.box_filter(x, r.expand(x.shape), border=border).backward(g)
    image_bytes = x.numel() * x.element_size()  # the output and the image gradient
    assert max(e.cpu_memory_usage for e in prof.events()) <= image_bytes
    want = torch.autograd.grad(torchsat.box_filter(x, r, border=border), x, g)[0]
    torch.testing.assert_close(x.grad, want, rtol=0, atol=0)


@pytest.mark.parametrize("border", BORDERS)
def test_gradgradcheck_input(border: str, route: str, gen: torch.Generator) -> None:
    x = torch.rand(1, 2, 4, 5, generator=gen, dtype=torch.float64, requires_grad=True)
    r = fractional_radii((1, 2, 4, 5), gen, 0, 4)
    assert gradgradcheck(lambda a: torchsat.box_filter(a, r, border=border), (x,))
    assert gradgradcheck(lambda a: torchsat.box_filter(a, (1.3, 2.8), border=border), (x,))


def test_gradcheck_float32_input_float64_radius_dtype(gen: torch.Generator) -> None:
    x = torch.rand(1, 1, 5, 5, generator=gen, requires_grad=True)
    r = fractional_radii((1, 1, 5, 5), gen).float().requires_grad_()
    gx, gr = torch.autograd.grad(torchsat.box_filter(x, r).sum(), (x, r))
    assert gx.dtype == torch.float32 and gr.dtype == torch.float32


@pytest.mark.usefixtures("restore_threads")
def test_route_above_the_local_radius_follows_memory(gen: torch.Generator) -> None:
    """Per-pixel radii up to 128 always take the strip-local tables; larger ones while the rings
    (one a thread) take no more memory than the image-sized tables, the faster route at every
    radius measured. Values and gradients agree with the image-sized table just above 128."""
    torch.set_num_threads(1)  # one ring
    route = torchsat._C.local_tables_route
    assert route(1, 3, 64, 64, 128.0, 128.0) and route(1, 1, 5, 5, 0.0, 0.0)
    assert not route(1, 3, 64, 64, 129.0, 129.0)  # a small image: its tables are the smaller
    # rings of 512 rows of 200 + 2 R cells (four lanes a cell; two at the scalar level, whose
    # rings then take half the memory) against 3 tables of 201 columns
    tall, short = (850, 800) if torchsat._C.build_config()["simd"] == "scalar" else (1700, 1500)
    assert route(1, 3, tall, 200, 140.0, 140.0) and not route(1, 3, short, 200, 140.0, 140.0)
    assert not route(1, 3, 1700, 200, 300.0, 300.0) and not route(1, 3, 1700, 200, 128.0, 1e6)
    shape = (1, 3, 1700, 200)
    x = torch.rand(shape, generator=gen, dtype=torch.float64, requires_grad=True)
    r = (128.5 + 11.5 * torch.rand(1, 1, *shape[2:], generator=gen, dtype=torch.float64)).requires_grad_()
    g = torch.randn(shape, generator=gen, dtype=torch.float64)
    results = []
    for local in (True, False):
        with local_tables(local):
            out = torchsat.box_filter(x, r, border="reflect")
            results.append((out, *torch.autograd.grad(out, (x, r), g)))
    for a, b in zip(*results):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)


#: Per-pixel radii above these take the table of channel cells under the zero extensions, per SIMD
#: level: (value forward, derivatives and image gradient), as measured (box_filter_table.cpp).
CELL_TABLE_RADII = {"scalar": (192.0, 160.0), "avx2": (224.0, 126.0), "avx512f": (160.0, 126.0)}


@pytest.mark.usefixtures("restore_threads")
@pytest.mark.parametrize("backward", [False, True], ids=["forward", "backward"])
def test_route_by_radius_and_border(backward: bool, simd_level: str) -> None:
    """Per-pixel radii up to a measured radius per SIMD level take the rings; larger ones, under
    the zero extensions, the table of channel cells (measured faster from there, and its memory
    does not grow with the box); under the other borders the rings while their memory allows, then
    the tables a plane. The image gradient takes the table from a smaller radius than the value."""
    torch.set_num_threads(1)
    route = torchsat._C.backward_route if backward else torchsat._C.forward_route
    above = CELL_TABLE_RADII[simd_level][backward]
    for border in ("normalize", "zeros"):
        assert route(1, 3, 2048, 2048, 64.0, 64.0, border) == "local"
        assert route(1, 3, 2048, 2048, above, 31.0, border) == "local"
        assert route(1, 3, 2048, 2048, above + 1.0, 31.0, border) == "cell table"
        assert route(1, 3, 2048, 2048, 31.0, above + 1.0, border) == "cell table"
        assert route(1, 3, 2048, 2048, 1024.0, 1024.0, border) == "cell table"
        assert route(1, 3, 64, 64, 129.0, 129.0, border) == "cell table"  # rings larger than the tables
        assert route(2, 5, 300, 200, 3000.0, 1.0, border) == "cell table"
    for border in ("reflect", "symmetric", "circular", "replicate"):
        assert route(1, 3, 2048, 2048, 385.0, 385.0, border) == "local"
        assert route(1, 3, 2048, 2048, 1024.0, 1024.0, border) == "tables"
        assert route(1, 3, 64, 64, 129.0, 129.0, border) == "tables"
    assert route(1, 3, 1, 1, 0.0, 0.0) == "local"


CELL_TABLE_SHAPES = [(1, 1, 1, 1), (1, 3, 1, 9), (2, 5, 7, 9), (1, 2, 33, 70), (3, 4, 16, 5)]


@pytest.mark.parametrize("border", ["zeros", "normalize"])
@pytest.mark.parametrize("shape", CELL_TABLE_SHAPES, ids=str)
def test_cell_table_against_the_tables_a_plane(border: str, shape, simd_level: str, both_paths, gen) -> None:
    """The table of channel cells (radii beyond the rings) against the float64 tables a plane: maps
    shared by the channels (cells of 1, 2 and 4 lanes, five channels in two groups), a map per
    channel (one lane), per-plane radii larger than the image, zero radii, boxes far wider than the
    image, channels-last and strided inputs, every float dtype, at every SIMD level."""
    n, c, h, w = shape
    x = torch.rand(shape, generator=gen, dtype=torch.float64) * 4 - 1
    shared = mixed_radii((n, 1, h, w), gen, hi=300.0)
    shared.view(-1)[0] = 300.0  # past the rings: the table of channel cells
    own = mixed_radii(shape, gen, hi=40.0)
    own.view(-1)[-1] = 300.0
    radii = [shared, own, (shared, 0.0), (0.0, own), 1e4, torch.full((c, 1, 1), 250.0, dtype=torch.float64)]
    for radius in radii:
        for layout in ("contiguous", "channels_last", "strided"):
            if layout == "channels_last":
                xl = x.contiguous(memory_format=torch.channels_last)
            elif layout == "strided":
                xl = torch.rand(n, c, h, 2 * w, generator=gen, dtype=torch.float64)[..., ::2]
            else:
                xl = x
            for dtype in (torch.float64, torch.float32, torch.float16):
                xd = xl.to(dtype)
                loc, tab = both_paths(lambda xd=xd, r=radius: torchsat.box_filter(xd, r, border=border))
                assert loc.dtype == dtype and loc.shape == tab.shape
                rtol, atol = {torch.float64: (1e-12, 1e-12), torch.float32: (1.2e-7, 1.2e-7)}.get(dtype, (1e-3, 1e-3))
                what = f"{dtype} {layout} {radius_desc(radius)}"
                torch.testing.assert_close(loc, tab, rtol=rtol, atol=atol, msg=lambda m, w=what: f"{w}: {m}")
                if layout == "channels_last" and c > 1 and h * w > 1:
                    assert loc.is_contiguous(memory_format=torch.channels_last)


@pytest.mark.parametrize("border", ["zeros", "normalize"])
@pytest.mark.parametrize("shape", CELL_TABLE_SHAPES, ids=str)
def test_cell_table_radius_derivatives(border: str, shape, simd_level: str, both_paths, gen) -> None:
    """``_box_filter_with_derivs`` on the table of channel cells against the tables a plane (the
    unit-gradient backward): one radius for both axes and a pair of maps, box edges exactly on the
    image's edges (the one-sided derivatives there), edges outside it (derivative 0: the table's
    extra row and column), zero radii (derivative 0), channels-last."""
    ops = torch.ops.torchsat
    n, c, h, w = shape
    x = torch.rand(shape, generator=gen, dtype=torch.float64)
    r = torch.rand(n, 1, h, w, generator=gen, dtype=torch.float64) * 60
    flat = r.view(-1)
    flat[::7] = torch.arange(0, flat.numel(), 7).remainder(w).double() + 0.5  # x0 = 0 exactly
    flat[1::5] = torch.arange(1, flat.numel(), 5).remainder(w).neg().add(w - 0.5).double()  # x1 = W
    flat[::11] = 0.0
    flat[0] = 300.0  # past the rings: the table of channel cells
    own = torch.rand(shape, generator=gen, dtype=torch.float64) * 40
    own.view(-1)[-1] = 300.0
    for ry, rx in [(r, None), (r, own), (own, r)]:
        for xl in (x, x.contiguous(memory_format=torch.channels_last)):
            for dtype in (torch.float64, torch.float32):
                xd = xl.to(dtype)
                got, want = both_paths(lambda xd=xd, ry=ry, rx=rx: ops._box_filter_with_derivs(xd, ry, rx, border))
                tol = 1e-10 if dtype == torch.float64 else 2e-6
                for name, a, b in zip(("value", "dV/dry", "dV/drx"), got, want):
                    assert a.dtype == b.dtype and a.shape == b.shape
                    torch.testing.assert_close(a, b, rtol=tol, atol=tol, msg=lambda m, q=name, d=dtype: f"{q} {d}: {m}")


@pytest.mark.usefixtures("restore_threads")
def test_cell_table_thread_count_and_nonfinite(gen: torch.Generator) -> None:
    """The table of channel cells gives the same bits at every thread count (its bands are fixed);
    a non-finite input takes the tables a plane, which keep NaN and Inf to the boxes covering them."""
    x = torch.rand(2, 3, 150, 170, generator=gen)
    r = torch.rand(2, 1, 150, 170, generator=gen) * 400
    assert torchsat._C.forward_route(2, 3, 150, 170, 400.0, 400.0) == "cell table"
    outs = []
    for threads in (1, 2, 3):
        torch.set_num_threads(threads)
        outs.append(torchsat.box_filter(x, r))
    assert all(torch.equal(outs[0], o) for o in outs[1:])
    x[1, 2, 40, 50] = float("nan")
    r[1, 0, :3, :3] = 0.0  # boxes that stay clear of the NaN
    with local_tables(False):
        want = torchsat.box_filter(x, r)
    got = torchsat.box_filter(x, r)
    torch.testing.assert_close(got, want, rtol=1.2e-7, atol=1.2e-7, equal_nan=True)
    assert torch.isfinite(got[1, 2, :3, :3]).all() and torch.isfinite(got[0]).all()


def image_gradient(g: torch.Tensor, radius: Any, border: str) -> torch.Tensor:
    """The image gradient of ``box_filter(x, radius, border)`` for the output gradient ``g``, from
    ``_box_filter_backward`` alone (no radius gradient asked for, so no input)."""
    ry, rx = (radius if isinstance(radius, tuple) else (radius, radius))
    ry, rx = (torch.as_tensor(r, dtype=torch.float64) for r in (ry, rx))
    return torch.ops.torchsat._box_filter_backward(g, None, ry, rx, border, [True, False, False], None, None)[0]


@pytest.mark.parametrize("border", ["zeros", "normalize"])
@pytest.mark.parametrize("shape", CELL_TABLE_SHAPES, ids=str)
def test_cell_table_image_gradient(border: str, shape, simd_level: str, both_paths, gen) -> None:
    """The image gradient from the table gradient of channel cells (the adjoint of the forward's
    table) against the tables a plane and, in float64, against the dense float64 reference: maps
    shared by the channels and a map per channel, pairs of maps, zero radii, boxes far wider than
    the image, channels-last and strided output gradients, float32 and float64."""
    n, c, h, w = shape
    shared = mixed_radii((n, 1, h, w), gen, hi=300.0)
    shared.view(-1)[0] = 300.0  # past the rings
    own = mixed_radii(shape, gen, hi=40.0)
    own.view(-1)[-1] = 300.0
    g = torch.rand(shape, generator=gen, dtype=torch.float64) * 2 - 1
    for radius in [shared, own, (shared, 0.0), (own, shared), torch.full((n, 1, h, w), 1e4, dtype=torch.float64)]:
        ry, rx = radius if isinstance(radius, tuple) else (radius, radius)
        ref = box_filter_grad_ref(g, ry, rx, border)
        for layout in ("contiguous", "channels_last", "strided"):
            if layout == "channels_last":
                gl = g.contiguous(memory_format=torch.channels_last)
            elif layout == "strided":
                gl = torch.zeros(n, c, h, 2 * w, dtype=torch.float64)[..., ::2].copy_(g)
            else:
                gl = g
            for dtype in (torch.float64, torch.float32):
                gd = gl.to(dtype)
                got, want = both_paths(lambda gd=gd, r=radius: image_gradient(gd, r, border))
                what = f"{dtype} {layout} {radius_desc(radius)}"
                assert got.dtype == dtype and got.shape == g.shape
                tol = 1e-12 if dtype == torch.float64 else 2e-6
                torch.testing.assert_close(got, want, rtol=tol, atol=tol, msg=lambda m, q=what: f"{q}: {m}")
                if dtype == torch.float64:
                    torch.testing.assert_close(got, ref, rtol=1e-10, atol=1e-10, msg=lambda m, q=what: f"{q}: {m}")
                if layout == "channels_last" and c > 1 and h * w > 1:
                    assert got.is_contiguous(memory_format=torch.channels_last), what


@pytest.mark.parametrize("border", ["zeros", "normalize"])
@pytest.mark.parametrize("huge", [2.0**40 + 0.5, 1e20, 1e300], ids=str)
def test_cell_table_image_gradient_huge_radii(border: str, huge: float, both_paths, gen) -> None:
    """Radii far past the image (up to 1e300, beyond any integer row count) on the table gradient:
    every box reaches every row, as on the tables a plane; under normalize such a box is the
    whole image's mean (the reference with the radius cut to the image's size)."""
    shape = (1, 3, 20, 30)
    g = torch.rand(shape, generator=gen, dtype=torch.float64) * 2 - 1
    r = torch.full((1, 1, 20, 30), huge, dtype=torch.float64)
    r[0, 0, 0, :5] = torch.tensor([0.0, 0.7, 3.5, 300.0, 12.25], dtype=torch.float64)
    assert torchsat._C.backward_route(*shape, huge, huge, border) == "cell table"
    got, want = both_paths(lambda: image_gradient(g, r, border))
    torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
    if border == "normalize":
        ref = box_filter_grad_ref(g, r.clamp(max=1e4), r.clamp(max=1e4), border)
        torch.testing.assert_close(got, ref, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("border", ["zeros", "normalize"])
def test_cell_table_training_step(border: str, simd_level: str, both_paths, gen) -> None:
    """A training step beyond the rings (image and radius gradients, through the derivatives of
    the forward and through the op's recomputing backward) agrees with the tables a plane."""
    shape = (2, 3, 23, 31)
    x = torch.rand(shape, generator=gen, dtype=torch.float64)
    g = torch.rand(shape, generator=gen, dtype=torch.float64) * 2 - 1
    r = mixed_radii((2, 1, 23, 31), gen, hi=300.0)
    r.view(-1)[0] = 300.0
    op = torch.ops.torchsat._box_filter_backward
    for rs in [(r,), (r, mixed_radii((1, 1, 23, 31), gen, hi=50.0))]:
        loc, tab = both_paths(lambda rs=rs: filter_and_grads(x, rs, border, g))
        for a, b in zip(loc, tab):
            torch.testing.assert_close(a, b, rtol=1e-11, atol=1e-11)
        ry, rx = (rs[0], rs[0]) if len(rs) == 1 else rs
        for dtype in (torch.float64, torch.float32):
            got, want = both_paths(
                lambda d=dtype, ry=ry, rx=rx: op(g.to(d), x.to(d), ry, rx, border, [True, True, True], None, None)
            )
            tol = 1e-11 if dtype == torch.float64 else 1e-4
            for name, a, b in zip(("image", "radius_y", "radius_x"), got, want):
                assert a.dtype == b.dtype and a.shape == b.shape, name
                torch.testing.assert_close(a, b, rtol=tol, atol=tol, msg=lambda m, q=name, d=dtype: f"{q} {d}: {m}")


@pytest.mark.usefixtures("restore_threads")
def test_cell_table_gradient_thread_count(gen: torch.Generator) -> None:
    """The table gradient of channel cells gives the same bits at every thread count: its slices
    and bands are fixed, their carries summed in one order."""
    shape = (2, 3, 150, 170)
    g = torch.rand(shape, generator=gen) * 2 - 1
    r = torch.rand(2, 1, 150, 170, generator=gen, dtype=torch.float64) * 400
    assert torchsat._C.backward_route(*shape, 400.0, 400.0) == "cell table"
    grads = []
    for threads in (1, 2, 3):
        torch.set_num_threads(threads)
        grads.append(image_gradient(g, r, "normalize"))
    assert all(torch.equal(grads[0], o) for o in grads[1:])


@pytest.mark.usefixtures("restore_threads")
def test_determinism(route: str, gen: torch.Generator) -> None:
    x = torch.rand(2, 3, 150, 170, generator=gen, requires_grad=True)
    r = (torch.rand(2, 3, 150, 170, generator=gen) * 20).requires_grad_()
    g = torch.rand(2, 3, 150, 170, generator=gen)

    def run() -> tuple[torch.Tensor, ...]:
        out = torchsat.box_filter(x, r, border="reflect")
        return (out, *torch.autograd.grad((out * g).sum(), (x, r)))

    assert_deterministic(run)


# ----------------------------------------------------------------------------- op registration


def test_opcheck_box_filter(gen: torch.Generator) -> None:
    op = torch.ops.torchsat.box_filter.default
    shape = (1, 2, 5, 6)

    def r(req: bool, s: tuple[int, ...] = shape) -> torch.Tensor:
        return fractional_radii(s, gen).requires_grad_(req)

    def x(req: bool, dtype: torch.dtype = torch.float64) -> torch.Tensor:
        return torch.rand(shape, generator=gen, dtype=dtype).requires_grad_(req)

    samples = [
        (x(True), r(False), r(False), "normalize", None, None),
        (x(False), r(True), r(False), "zero", None, None),
        (x(True), r(True), r(True, (2, 1, 1)), "reflect", None, None),
        (x(False), r(False), r(False), "wrap", None, None),
        (x(True, torch.float32), r(False).float(), r(True).float(), "replicate", torch.float32, None),
        (x(True, torch.float32), r(False).float(), r(False).float(), "normalize", None, torch.tensor(0.5)),
    ]
    for args in samples:
        torch.library.opcheck(op, args)


def test_opcheck_box_filter_backward(gen: torch.Generator) -> None:
    op = torch.ops.torchsat._box_filter_backward.default
    x = torch.rand(1, 2, 5, 6, generator=gen, dtype=torch.float64, requires_grad=True)
    ry = fractional_radii((1, 2, 5, 6), gen).requires_grad_()
    rx = fractional_radii((2, 1, 1), gen)
    g = torch.rand(1, 2, 5, 6, generator=gen, dtype=torch.float64)
    for border, inputs in [("reflect", (x, ry)), ("normalize", (ry,)), ("zero", (x,))]:
        ry_ = ry if any(ry is b for b in inputs) else ry.detach()
        out = torchsat.box_filter(x, (ry_, rx), border=border)
        calls = capture_calls(op, lambda out=out, inputs=inputs: torch.autograd.grad((out * g).sum(), inputs))
        assert calls, "box_filter's backward did not call torchsat::_box_filter_backward"
        for args, kwargs in calls:
            torch.library.opcheck(op, args, kwargs)


def test_opcheck_box_filter_backward_image_path_requires_grad(gen: torch.Generator) -> None:
    # The image path is twice differentiable: opcheck with a differentiable grad argument.
    op = torch.ops.torchsat._box_filter_backward.default
    x = torch.rand(1, 2, 5, 6, generator=gen, dtype=torch.float64)
    ry = fractional_radii((1, 2, 5, 6), gen)
    rx = fractional_radii((1, 2, 5, 6), gen)
    g = torch.rand(1, 2, 5, 6, generator=gen, dtype=torch.float64, requires_grad=True)
    torch.library.opcheck(op, (g, x, ry, rx, "wrap", [True, False, False]))


def test_double_backward_through_radius_is_a_clear_error(gen: torch.Generator) -> None:
    x = torch.rand(1, 1, 4, 5, generator=gen, dtype=torch.float64, requires_grad=True)
    r = fractional_radii((1, 1, 4, 5), gen).requires_grad_()
    (gr,) = torch.autograd.grad(torchsat.box_filter(x, r).sum(), r, create_graph=True)
    with pytest.raises(NotImplementedError, match="radius"):
        torch.autograd.grad(gr.sum(), x)


def test_compile(route: str, gen: torch.Generator) -> None:
    torch._dynamo.reset()

    def f(x: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
        return torchsat.box_filter(x * 2.0, (r, r + 0.5), border="reflect") - 1.0

    # aot_eager: capture, fake kernels and AOT autograd; Inductor runs every op in test_nn/test_func
    cf = torch.compile(f, fullgraph=True, backend="aot_eager")
    x = torch.rand(2, 3, 9, 10, generator=gen, requires_grad=True)
    r = (torch.rand(1, 3, 9, 10, generator=gen) * 3).requires_grad_()
    out, ref = cf(x, r), f(x, r)
    torch.testing.assert_close(out, ref)
    for a, b in zip(torch.autograd.grad(out.sum(), (x, r)), torch.autograd.grad(ref.sum(), (x, r))):
        torch.testing.assert_close(a, b)


# ----------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    "radius", [-1.0, float("nan"), (1.0, -0.5), (float("nan"), 1.0), "tensor_negative", "tensor_nan"]
)
def test_bad_radius_value(radius: object) -> None:
    x = torch.rand(1, 1, 4, 4)
    if radius == "tensor_negative":
        radius = torch.tensor([[1.0, -1.0], [1.0, 1.0]]).repeat(2, 2)
    elif radius == "tensor_nan":
        radius = torch.tensor([[1.0, float("nan")], [1.0, 1.0]]).repeat(2, 2)
    with pytest.raises(ERRORS, match=r"(?i)radius"):
        torchsat.box_filter(x, radius)


@pytest.mark.parametrize("shape", [(5,), (1, 1, 3, 4), (2, 1, 1, 1), (1, 1, 4, 4, 4)], ids=str)
def test_bad_radius_shape(shape: tuple[int, ...]) -> None:
    x = torch.rand(1, 1, 4, 4)
    with pytest.raises(ERRORS, match=r"(?i)radius"):
        torchsat.box_filter(x, torch.ones(shape))
    with pytest.raises(ERRORS, match=r"(?i)radius"):
        torchsat.box_filter(x, (1.0, torch.ones(shape)))


def test_bad_radius_names_the_axis() -> None:
    x = torch.rand(1, 1, 4, 4)
    with pytest.raises(ERRORS, match=r"radius_x"):
        torchsat.box_filter(x, (1.0, -0.5))
    with pytest.raises(ERRORS, match=r"radius_y"):
        torchsat.box_filter(x, (torch.ones(3), 1.0))
    with pytest.raises(ERRORS, match=r"(?i)radius"):
        torchsat.box_filter(x, float("inf"))


def test_bad_offset_shape() -> None:
    with pytest.raises(ERRORS, match=r"(?i)offset"):
        torchsat.box_filter(torch.rand(1, 1, 4, 4), 1.0, value_offset=torch.ones(3, 1, 1))


def test_bad_radius_container() -> None:
    x = torch.rand(1, 1, 4, 4)
    with pytest.raises(ERRORS, match=r"(?i)radius"):
        torchsat.box_filter(x, (1.0, 2.0, 3.0))


def test_bad_radius_device() -> None:
    x = torch.rand(1, 1, 4, 4)
    with pytest.raises(ERRORS, match=r"(?i)radius|device"):
        torchsat.box_filter(x, torch.ones(1, 1, 4, 4, device="meta"))


def test_bad_input() -> None:
    with pytest.raises(ERRORS, match=r"(?i)input"):
        torchsat.box_filter(torch.rand(5), 1.0)
    with pytest.raises(ERRORS, match=r"(?i)input"):
        torchsat.box_filter(torch.zeros(3, 3, dtype=torch.complex64), 1.0)


def test_bad_border() -> None:
    with pytest.raises(ERRORS, match=r"(?i)border.*bogus|bogus.*border"):
        torchsat.box_filter(torch.rand(1, 1, 4, 4), 1.0, border="bogus")


def test_bad_table_options() -> None:
    x = torch.rand(1, 1, 4, 4)
    with pytest.raises(ERRORS, match=r"(?i)table_dtype"):
        torchsat.box_filter(x, 1.0, table_dtype=torch.float16)
    with pytest.raises(ERRORS, match=r"(?i)offset"):
        torchsat.box_filter(x, 1.0, value_offset="median")


EPS64 = 2.0**-52
F32_ATOL = 1e-6
GRAD_RTOL, GRAD_ATOL = 1e-9, 1e-10
TINY = 0.05  # random fractional radii in the gradient tests stay above this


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


# ============================================================================= routes: strip-local tables
# The same call with the strip-local tables (the default for radii <= 128) and with the
# image-sized table (set_local_tables(False)); tolerances: see the module docstring.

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


# ----------------------------------------------------------------------------- local forward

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


# ----------------------------------------------------------------------------- local gradients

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


# ----------------------------------------------------------------------------- local determinism


@pytest.mark.usefixtures("restore_threads")
@pytest.mark.parametrize("kind", ["pixel_shared", "pixel"])
def test_determinism_local_tables(kind: str, gen: torch.Generator) -> None:
    shape = (1, 3, 200, 600)
    x = torch.rand(shape, generator=gen, requires_grad=True)
    r = (radii_for(kind, shape, gen, 10.0)[0].float()).requires_grad_()
    g = torch.rand(shape, generator=gen)

    def run() -> tuple[torch.Tensor, ...]:
        out = torchsat.box_filter(x, r, border="reflect")
        return (out, *torch.autograd.grad((out * g).sum(), (x, r)))

    with local_tables(True):
        assert_deterministic(run)


# ----------------------------------------------------------------------------- local half precision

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


# ----------------------------------------------------------------------------- local fallbacks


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
def test_radius_above_128_takes_an_image_sized_table(border: str, both_paths, gen: torch.Generator) -> None:
    """Boxes the rings do not take read an image-sized table: under the zero extensions the table
    of channel cells (the same float64 sums as the tables a plane, in another order), under the
    other borders the tables a plane, bit for bit the route of ``set_local_tables(False)``."""
    x = torch.rand(1, 2, 10, 10, generator=gen, dtype=torch.float64)
    rmap = mixed_radii((1, 1, 10, 10), gen)
    rmap[0, 0, 3, 4] = 200.0  # one large box sends the whole call to the image-sized table
    for radius in [200.0, (0.5, 128.5), rmap]:
        for dtype in (torch.float64, torch.float32):
            xd = x.to(dtype)
            loc, tab = both_paths(lambda xd=xd, radius=radius: torchsat.box_filter(xd, radius, border=border))
            if border in ("zeros", "normalize"):
                tol = 1e-12 if dtype == torch.float64 else 1.2e-7  # float32: one rounding of nearly equal sums
                torch.testing.assert_close(loc, tab, rtol=tol, atol=tol, msg=f"{border} {dtype} {radius_desc(radius)}")
            else:
                assert torch.equal(loc, tab), (border, dtype, radius_desc(radius))
    # a training step: under the zero extensions the value, the radius derivatives and the image
    # gradient from the table of channel cells, under the other borders from the tables a plane
    g = torch.rand(x.shape, generator=gen, dtype=torch.float64)
    loc, tab = both_paths(lambda: filter_and_grads(x, (rmap,), border, g))
    for a, b in zip(loc, tab):
        if border in ("zeros", "normalize"):
            torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
        else:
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
                    # A float32 radius gets a float32 gradient: a broadcast one is a float32 sum
                    # over the pixels it serves, whose rounding grows like the square root of
                    # their count (a per-channel radius here: 1558 pixels, terms cancelling).
                    atol = 1e-6 * math.sqrt(xx.numel() / a.numel())
                    torch.testing.assert_close(a, b.float(), rtol=1e-6, atol=atol, equal_nan=True, msg=info)


# ============================================================================= routes: derivatives in the forward
# torchsat.box_filter with a radius map that wants a gradient calls _box_filter_with_derivs (the
# forward returns d(output)/d(radius) too); torch.ops.torchsat.box_filter recomputes them in the
# backward. Both routes, on both table routes, and the op itself.

OP = torch.ops.torchsat._box_filter_with_derivs.default
BWD = torch.ops.torchsat._box_filter_backward.default


def derivs_grads(x: torch.Tensor, rs: tuple[torch.Tensor, ...], border: str, g: torch.Tensor, recompute: bool) -> tuple:
    """(out, grad_input, radius grads...) through the derivatives route or the recompute route."""
    x = x.detach().clone().requires_grad_()
    rs = tuple(r.detach().clone().requires_grad_() for r in rs)
    ry, rx = (rs[0], rs[0]) if len(rs) == 1 else rs
    if recompute:
        out = torch.ops.torchsat.box_filter(x, ry, rx, border)
    else:
        out = torchsat.box_filter(x, rs[0] if len(rs) == 1 else rs, border=border)
    return (out.detach(), *torch.autograd.grad((out * g).sum(), (x, *rs)))


@pytest.mark.parametrize("kind", GRAD_KINDS)
@pytest.mark.parametrize("shape", GRAD_SHAPES, ids=shape_id)
@pytest.mark.parametrize("border", BORDERS)
def test_derivs_and_recompute_routes_agree(
    border: str, shape: tuple[int, ...], kind: str, route: str, gen: torch.Generator
) -> None:
    x = torch.rand(shape, generator=gen, dtype=torch.float64)
    g = torch.rand(shape, generator=gen, dtype=torch.float64) * 2 - 1
    for rs in grad_radii(kind, shape, gen):
        a_all = derivs_grads(x, rs, border, g, recompute=False)
        b_all = derivs_grads(x, rs, border, g, recompute=True)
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
        # float64: table rounding (boxes up to 61 pixels wide, wrapping), as in the strip-local tests above
        tol = (1e-5, 1e-6) if dtype == torch.float32 else (GRAD_RTOL, GRAD_ATOL)
        if rs[1] is None:
            assert dx.numel() == 0
            assert_close(dy, (gy.double() + gx.double()).to(dtype), *tol, "isotropic: dV/dry + dV/drx")
        else:
            assert_close(dy, gy, *tol, "dV/dry")
            assert_close(dx, gx, *tol, "dV/drx")


@pytest.mark.parametrize("case", ["per_plane", "radius_above_128", "non_finite", "float16", "bfloat16", "empty", "1x1"])
def test_with_derivs_fallbacks(case: str, gen: torch.Generator) -> None:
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


def test_functional_picks_the_derivs_route(gen: torch.Generator) -> None:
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


def test_opcheck_box_filter_with_derivs(gen: torch.Generator) -> None:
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


def test_compile_with_derivs_matches_eager(gen: torch.Generator) -> None:
    torch._dynamo.reset()

    def f(x: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
        return torchsat.box_filter(x * 2.0, r + 0.25, border="wrap")

    x = torch.rand(2, 3, 9, 10, generator=gen, requires_grad=True)
    r = (torch.rand(2, 1, 9, 10, generator=gen) * 3).requires_grad_()
    g = torch.rand(2, 3, 9, 10, generator=gen)
    eager = f(x, r)
    eg = torch.autograd.grad((eager * g).sum(), (x, r))
    compiled = torch.compile(f, fullgraph=True, backend="aot_eager")(x, r)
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
