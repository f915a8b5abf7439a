"""Channels-last inputs: box_filter and sat read them as they are and keep their layout.

A 4-d tensor that is channels-last and not also contiguous gives channels-last results from
``box_filter`` (the value, ``_box_filter_with_derivs``'s derivatives, the image gradient) and from
``sat`` (the table, its backward), on every route: the per-plane running sums, the strip-local
tables, and the image-sized tables. Values against the float64 reference at every SIMD level the
CPU runs, with fixed, per-plane and per-pixel radii (maps that are channels-last themselves too),
every border, float32 and float64, C = 1 .. 17, odd and empty shapes; gradients by gradcheck;
strides of the fake kernels by opcheck and torch.compile.
"""

from __future__ import annotations

import contextlib
import zlib
from collections.abc import Iterator

import pytest
import torch
from reference import BORDERS, box_filter_ref, sat_backward_ref, sat_ref

import torchsat
from torchsat import _C

CL = torch.channels_last
OPS = torch.ops.torchsat


def _cl(t: torch.Tensor) -> torch.Tensor:
    return t.contiguous(memory_format=CL)


def _is_cl(t: torch.Tensor) -> bool:
    """Channels-last strides (for C = 1 or H = W = 1 also contiguous ones, the same memory)."""
    return t.is_contiguous(memory_format=CL)


def _strictly_cl(t: torch.Tensor) -> bool:
    return t.is_contiguous(memory_format=CL) and not t.is_contiguous()


@contextlib.contextmanager
def local_tables(enabled: bool) -> Iterator[None]:
    previous = _C.set_local_tables(enabled)
    try:
        yield
    finally:
        _C.set_local_tables(previous)


def _radius(gen: torch.Generator, *shape: int, lo: float = 0.0, hi: float = 3.5) -> torch.Tensor:
    return lo + (hi - lo) * torch.rand(shape, generator=gen, dtype=torch.float64)


def _radii(gen: torch.Generator, n: int, c: int, h: int, w: int) -> dict[str, object]:
    """The radius forms of the routes: fixed, per plane (per channel), per pixel (shared, per channel)."""
    per_channel = _radius(gen, c, 1, 1, lo=0.2)
    shared_map = _radius(gen, n, 1, h, w)
    channel_map = _cl(_radius(gen, n, c, h, w))  # a radius map that is channels-last itself
    return {
        "fixed": 2.3,
        "fixed_sub_pixel": (0.3, 1.25),
        "fixed_wide": 40.5,  # wider than the image
        "per_channel": (per_channel, 0.9),
        "shared_map": shared_map,
        "channel_map": (channel_map, shared_map.float()),
        "map_and_fixed": (shared_map, 1.5),
        "map_beyond_local": _radius(gen, n, 1, h, w, lo=100.0, hi=140.0),  # r_max > 128: image-sized table
    }


SHAPES = [(2, 3, 7, 9), (1, 4, 6, 5), (1, 1, 5, 6), (1, 17, 3, 5), (1, 2, 1, 7)]


_REFERENCE: dict[tuple, torch.Tensor] = {}  # the slow reference, computed once for all levels


@pytest.mark.parametrize("border", BORDERS)
@pytest.mark.parametrize("shape", SHAPES, ids=lambda s: "x".join(map(str, s)))
def test_box_filter_channels_last_vs_reference(simd_level: str, border: str, shape: tuple) -> None:
    gen = torch.Generator().manual_seed(zlib.crc32(repr((border, shape)).encode()))
    x = _cl(torch.randn(shape, generator=gen, dtype=torch.float64))
    for name, radius in _radii(gen, *shape).items():
        ry, rx = radius if isinstance(radius, tuple) else (radius, radius)
        key = (border, shape, name)
        if key not in _REFERENCE:
            _REFERENCE[key] = box_filter_ref(x, ry, rx, border)
        ref = _REFERENCE[key]
        for local in (True, False):
            with local_tables(local):
                out = torchsat.box_filter(x, radius, border=border)
                out32 = torchsat.box_filter(x.float(), radius, border=border)
            assert _is_cl(out) and _is_cl(out32), (name, local, out.stride())
            assert out.is_contiguous() == x.is_contiguous()
            torch.testing.assert_close(out, ref, rtol=1e-10, atol=1e-10, msg=lambda m, n=name: f"{n}: {m}")
            torch.testing.assert_close(out32.double(), ref, rtol=2e-6, atol=2e-6)


# A radius per channel on a channels-last image: the grouped per-plane task with a box per lane
# (C up to 16 a task, 17 splits 16 + 1), radii sub-pixel to wider than the image, one per axis.
PER_CHANNEL_SHAPES = [(2, 3, 9, 11), (1, 2, 5, 7), (1, 4, 6, 1), (1, 5, 1, 6), (1, 16, 4, 5), (1, 17, 3, 4)]


def _per_channel_radii(gen: torch.Generator, n: int, c: int, h: int, w: int) -> dict[str, object]:
    spread = _radius(gen, c, 1, 1, lo=0.1, hi=4.0)
    spread[0] = 0.3  # a sub-pixel box next to wider ones
    return {
        "c11": spread,
        "nc11": _radius(gen, n, c, 1, 1, lo=0.4, hi=3.0),
        "per_axis": (_radius(gen, c, 1, 1, lo=0.0, hi=2.5), _radius(gen, n, c, 1, 1, lo=0.5, hi=3.5)),
        "integer": (torch.arange(c, dtype=torch.float64).view(c, 1, 1) % 3 + 1.0),
        "wide": _radius(gen, c, 1, 1, lo=1.0, hi=float(max(h, w)) + 6.0),  # boxes past the image
        "one_axis_per_channel": (1.75, _radius(gen, c, 1, 1, lo=0.2, hi=3.0)),
    }


@pytest.mark.parametrize("border", BORDERS)
@pytest.mark.parametrize("shape", PER_CHANNEL_SHAPES, ids=lambda s: "x".join(map(str, s)))
def test_box_filter_channels_last_radius_per_channel(simd_level: str, border: str, shape: tuple) -> None:
    gen = torch.Generator().manual_seed(zlib.crc32(repr(("per_channel", border, shape)).encode()))
    x = _cl(torch.randn(shape, generator=gen, dtype=torch.float64))
    for name, radius in _per_channel_radii(gen, *shape).items():
        ry, rx = radius if isinstance(radius, tuple) else (radius, radius)
        key = ("per_channel", border, shape, name)
        if key not in _REFERENCE:
            _REFERENCE[key] = box_filter_ref(x, ry, rx, border)
        ref = _REFERENCE[key]
        out = torchsat.box_filter(x, radius, border=border)
        out32 = torchsat.box_filter(x.float(), radius, border=border)
        assert _is_cl(out) and _is_cl(out32) and out.is_contiguous() == x.is_contiguous(), (name, out.stride())
        torch.testing.assert_close(out, ref, rtol=1e-12, atol=1e-12, msg=lambda m, n=name: f"{n}: {m}")
        torch.testing.assert_close(out32.double(), ref, rtol=2e-6, atol=2e-6, msg=lambda m, n=name: f"{n}: {m}")
        # the value and the radius derivatives (the training forward), against the contiguous route
        ry_t = torch.as_tensor(ry, dtype=torch.float64)
        rx_t = None if not isinstance(radius, tuple) else torch.as_tensor(rx, dtype=torch.float64)
        got = OPS._box_filter_with_derivs(x, ry_t, rx_t, border)
        want = OPS._box_filter_with_derivs(x.contiguous(), ry_t, rx_t, border)
        torch.testing.assert_close(got[0], ref, rtol=1e-12, atol=1e-12)
        for a, b in zip(got, want):
            assert a.numel() == 0 or _is_cl(a)
            torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.float16, torch.bfloat16])
def test_box_filter_channels_last_radius_per_channel_large(simd_level: str, dtype: torch.dtype) -> None:
    """Several strips and bands, every item its own radii, and boxes too tall for the lanes' ring."""
    gen = torch.Generator().manual_seed(29)
    x = torch.rand(2, 3, 300, 530, generator=gen).to(dtype)
    exact = dtype == torch.float64
    for radius in (
        _radius(gen, 3, 1, 1, lo=0.2, hi=9.0),
        (_radius(gen, 2, 3, 1, 1, hi=5.0), _radius(gen, 3, 1, 1, lo=20.0, hi=60.0)),
        torch.tensor([300.5, 2.0, 0.3], dtype=torch.float64).view(3, 1, 1),  # one plane per task
    ):
        for border in ("reflect", "normalize"):
            out = torchsat.box_filter(_cl(x), radius, border=border)
            assert _strictly_cl(out)
            want = torchsat.box_filter(x, radius, border=border)
            # both round float64 box means that agree to float64 rounding: at most a unit apart
            tol = 1e-12 if exact else torch.finfo(dtype).eps
            torch.testing.assert_close(out.double(), want.double(), rtol=tol, atol=tol)


@pytest.mark.parametrize("border", BORDERS)
def test_box_filter_channels_last_radius_per_channel_gradcheck(border: str) -> None:
    gen = torch.Generator().manual_seed(31)
    x = _cl(torch.rand(2, 3, 5, 6, generator=gen, dtype=torch.float64)).requires_grad_()
    r_c = _radius(gen, 3, 1, 1, lo=0.6, hi=2.4).requires_grad_()
    r_nc = _radius(gen, 2, 3, 1, 1, lo=0.6, hi=2.4).requires_grad_()
    for fn, inputs in (
        (lambda a, r: torchsat.box_filter(a, r, border=border), (x, r_c)),
        (lambda a, r: torchsat.box_filter(a, (r, 0.8), border=border), (x, r_nc)),
    ):
        assert torch.autograd.gradcheck(fn, inputs)
        out = fn(*inputs)
        g_x, g_r = torch.autograd.grad(out, inputs, _cl(torch.ones_like(out)))
        assert _strictly_cl(out) and _strictly_cl(g_x) and g_r.shape == inputs[1].shape


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_box_filter_channels_last_matches_contiguous(simd_level: str, dtype: torch.dtype) -> None:
    gen = torch.Generator().manual_seed(7)
    # larger than one strip and one band of the kernels
    x = torch.rand(2, 3, 300, 530, generator=gen, dtype=dtype)
    tol = {"rtol": 1e-12, "atol": 1e-12} if dtype == torch.float64 else {"rtol": 2e-6, "atol": 2e-6}
    for radius in (2.5, (7.25, 0.5), _radius(gen, 2, 1, 300, 530).to(dtype), (_cl(_radius(gen, 2, 3, 300, 530)), 3.0)):
        out = torchsat.box_filter(_cl(x), radius, border="reflect")
        assert _strictly_cl(out)
        torch.testing.assert_close(out, torchsat.box_filter(x, radius, border="reflect"), **tol)


def test_box_filter_channels_last_non_finite_and_options() -> None:
    gen = torch.Generator().manual_seed(3)
    x = torch.rand(1, 3, 6, 7, generator=gen, dtype=torch.float64)
    x[0, 1, 2, 3] = float("nan")
    x[0, 2, 4, 1] = float("inf")
    for kwargs in ({}, {"table_dtype": torch.float32}, {"value_offset": "mean"}):
        for radius in (1.5, _radius(gen, 1, 1, 6, 7)):
            out = torchsat.box_filter(_cl(x), radius, **kwargs)
            assert _strictly_cl(out)
            torch.testing.assert_close(out, torchsat.box_filter(x, radius, **kwargs), rtol=0, atol=0, equal_nan=True)


def test_box_filter_channels_last_empty() -> None:
    for shape in ((0, 3, 4, 5), (2, 3, 0, 5), (2, 3, 4, 0)):
        x = _cl(torch.rand(shape))
        # an empty tensor is contiguous (is_contiguous() is true): its results are too
        for radius in (1.5, torch.rand(shape[0], 1, *shape[2:], dtype=torch.float64)):
            out = torchsat.box_filter(x, radius)
            assert out.shape == x.shape and out.is_contiguous()
        table = torchsat.sat(x)
        assert table.shape == (*shape[:2], shape[2] + 1, shape[3] + 1)
        assert table.is_contiguous(memory_format=CL if _strictly_cl(x) else torch.contiguous_format)
        assert not table.any()


@pytest.mark.parametrize("border", ["normalize", "zeros", "reflect", "circular"])
def test_box_filter_channels_last_gradcheck(border: str) -> None:
    gen = torch.Generator().manual_seed(11)
    x = _cl(torch.rand(1, 3, 5, 6, generator=gen, dtype=torch.float64)).requires_grad_()
    r_map = _radius(gen, 1, 1, 5, 6, lo=0.6, hi=2.4).requires_grad_()
    r_cl = _cl(_radius(gen, 1, 3, 5, 6, lo=0.6, hi=2.4)).requires_grad_()
    cases = [
        (lambda a: torchsat.box_filter(a, 1.7, border=border), (x,)),
        (lambda a, r: torchsat.box_filter(a, (r, 0.8), border=border), (x, r_map)),
        (lambda a, r: torchsat.box_filter(a, r, border=border), (x, r_cl)),
    ]
    for local in (True, False):
        with local_tables(local):
            for fn, inputs in cases:
                assert torch.autograd.gradcheck(fn, inputs)
                fixed = [t.detach() for t in inputs[1:]]
                assert torch.autograd.gradgradcheck(lambda a, fn=fn, fixed=fixed: fn(a, *fixed), (x,))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_box_filter_channels_last_gradients_layout_and_values(simd_level: str, dtype: torch.dtype) -> None:
    gen = torch.Generator().manual_seed(5)
    x = torch.rand(2, 4, 19, 23, generator=gen, dtype=dtype)
    w = torch.randn(x.shape, generator=gen, dtype=dtype)
    tol = {"rtol": 1e-10, "atol": 1e-10} if dtype == torch.float64 else {"rtol": 1e-5, "atol": 1e-5}
    for local in (True, False):
        with local_tables(local):
            for kind in ("fixed", "per_channel", "map", "map_cl"):
                grads = []
                for layout in ("contiguous", "channels_last"):
                    xx = (_cl(x) if layout == "channels_last" else x.clone()).requires_grad_()
                    if kind == "fixed":
                        r, leaves = 2.75, (xx,)
                    elif kind == "per_channel":
                        r = (0.3 + torch.arange(4, dtype=dtype).view(4, 1, 1)).requires_grad_()
                        leaves = (xx, r)
                    else:
                        r = torch.rand(2, 1 if kind == "map" else 4, 19, 23, generator=gen.manual_seed(9), dtype=dtype)
                        r = (3 * r if kind == "map" else _cl(3 * r)).requires_grad_()
                        leaves = (xx, r)
                    out = torchsat.box_filter(xx, r, border="symmetric")
                    assert out.stride() == xx.stride()
                    g_out = w if layout == "contiguous" else _cl(w)
                    gs = torch.autograd.grad(out, leaves, g_out)
                    assert gs[0].stride() == xx.stride(), (kind, layout, gs[0].stride())
                    # the graph's own gradient, not a copy made by the leaf's accumulation
                    (g_sum,) = torch.autograd.grad((torchsat.box_filter(xx, r, border="symmetric") * g_out).sum(), xx)
                    assert _is_cl(g_sum) == (layout == "channels_last")
                    grads.append(gs)
                for a, b in zip(*grads):
                    torch.testing.assert_close(a, b, **tol)


def test_box_filter_ops_keep_the_layout() -> None:
    gen = torch.Generator().manual_seed(2)
    x = _cl(torch.rand(2, 3, 6, 7, generator=gen, dtype=torch.float64))
    r = _radius(gen, 2, 1, 6, 7)
    out, dy, dx = OPS._box_filter_with_derivs(x, r, r * 0.5, "reflect")
    assert _strictly_cl(out) and _strictly_cl(dy) and _strictly_cl(dx)
    out_c, dy_c, dx_c = OPS._box_filter_with_derivs(x.contiguous(), r, r * 0.5, "reflect")
    for a, b in ((out, out_c), (dy, dy_c), (dx, dx_c)):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
    _, dyi, dxi = OPS._box_filter_with_derivs(x, r, None, "reflect")
    assert _strictly_cl(dyi) and dxi.numel() == 0
    g = torch.rand(x.shape, generator=gen, dtype=torch.float64)
    for grad in (_cl(g), g):
        gi, gy, gx = OPS._box_filter_backward(grad, x, r, r * 0.5, "reflect", [True, True, True])
        assert gi.is_contiguous(memory_format=CL if grad is not g else torch.contiguous_format)
        gi_c, gy_c, gx_c = OPS._box_filter_backward(g, x.contiguous(), r, r * 0.5, "reflect", [True, True, True])
        for a, b in ((gi, gi_c), (gy, gy_c), (gx, gx_c)):
            torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
        # with the derivative maps (the training step's backward)
        gi, gy, gx = OPS._box_filter_backward(grad, x, r, r * 0.5, "reflect", [True, True, True], dy, dx)
        for a, b in ((gi, gi_c), (gy, gy_c), (gx, gx_c)):
            torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize(
    "dtype", [torch.float32, torch.float64, torch.float16, torch.uint8, torch.int32, torch.int64, torch.bool]
)
def test_sat_channels_last(simd_level: str, dtype: torch.dtype) -> None:
    gen = torch.Generator().manual_seed(13)
    # C = 2, 3, 4 run the vectorised cell scan (whole groups of 4 or 8 cells, then a tail), other C lane by lane
    shapes = ((2, 3, 9, 11), (1, 5, 1, 6), (1, 17, 6, 1), (3, 4, 300, 7), (1, 2, 4, 37), (2, 4, 3, 19), (1, 3, 2, 64))
    for shape in shapes:
        base = torch.rand(shape, generator=gen, dtype=torch.float64)
        x = (base * 50).to(dtype) if not dtype.is_floating_point else (base - 0.5).to(dtype)
        for algorithm in ("auto", "doubling"):
            table = torchsat.sat(_cl(x), algorithm=algorithm)
            assert _is_cl(table) and table.shape == (*shape[:2], shape[2] + 1, shape[3] + 1)
            assert table.dtype == torchsat.sat(x).dtype
            ref = sat_ref(x)
            if dtype.is_floating_point:
                tol = 1e-12 if dtype == torch.float64 else 2.0**-23 * float(sat_ref(x.abs()).amax())
                torch.testing.assert_close(table.double(), ref, rtol=1e-12, atol=tol)
            else:
                torch.testing.assert_close(table, ref.to(table.dtype), rtol=0, atol=0)


def test_sat_channels_last_backward() -> None:
    gen = torch.Generator().manual_seed(17)
    x = _cl(torch.rand(2, 3, 5, 4, generator=gen, dtype=torch.float64)).requires_grad_()
    table = torchsat.sat(x)
    g = torch.randn(table.shape, generator=gen, dtype=torch.float64)
    for grad in (_cl(g), g):
        (gx,) = torch.autograd.grad(table, x, grad, retain_graph=True)
        assert _strictly_cl(gx)
        torch.testing.assert_close(gx, sat_backward_ref(g), rtol=1e-12, atol=1e-12)
    assert _strictly_cl(OPS._sat_backward(_cl(g)))
    assert torch.autograd.gradcheck(torchsat.sat, (x,))


def test_opcheck_channels_last() -> None:
    gen = torch.Generator().manual_seed(19)
    x = _cl(torch.rand(1, 3, 5, 6, generator=gen, dtype=torch.float64))
    r = _radius(gen, 1, 1, 5, 6, lo=0.3)
    r_cl = _cl(_radius(gen, 1, 3, 5, 6, lo=0.3))
    for args in (
        (x.requires_grad_(), torch.tensor(1.5, dtype=torch.float64), torch.tensor(0.7, dtype=torch.float64)),
        (x.detach(), r.requires_grad_(), r_cl),
    ):
        torch.library.opcheck(OPS.box_filter.default, (*args, "reflect", None, None))
    torch.library.opcheck(OPS._box_filter_with_derivs.default, (x.detach(), r.detach(), r_cl, "normalize"))
    g = _cl(torch.rand(x.shape, generator=gen, dtype=torch.float64))
    torch.library.opcheck(
        OPS._box_filter_backward.default, (g, x.detach(), r.detach(), r_cl, "circular", [True, True, True])
    )
    torch.library.opcheck(OPS.sat.default, (x.detach(),))
    torch.library.opcheck(OPS._sat_backward.default, (_cl(torch.rand(1, 3, 6, 7, generator=gen)),))


def test_compile_channels_last() -> None:
    gen = torch.Generator().manual_seed(23)
    x = _cl(torch.rand(2, 3, 8, 9, generator=gen))
    r = _radius(gen, 2, 1, 8, 9).float()

    def fn(a: torch.Tensor, rr: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return torchsat.box_filter(a, 1.5), torchsat.box_filter(a, rr), torchsat.sat(a)

    got = torch.compile(fn, fullgraph=True)(x, r)
    want = fn(x, r)
    for a, b in zip(got, want):
        assert a.stride() == b.stride() and _strictly_cl(a)
        torch.testing.assert_close(a, b, rtol=0, atol=0)
