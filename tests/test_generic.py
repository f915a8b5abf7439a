"""The device-generic operators (csrc/ops/generic/) against the native CPU kernels.

``torch.ops.torchsat._<op>_generic`` is the ATen-op implementation that serves ``<op>`` on CUDA,
MPS and XPU, registered on the CPU too so that it can be compared here with the CPU kernel on the
same inputs: fresh random images, every border, scalar, per-plane and per-pixel radii, pairs of
maps, r = 0, boxes wider than the image, odd, 1x1 and empty shapes, strides, dtypes, non-finite
inputs, and the same errors for bad inputs.

Tolerances: float64 results agree to 1e-12 relative to the largest table entry the boxes read
(the scale of a table lookup's rounding; for the small images here at most 2.6e2 times the
largest pixel), float32 ones to their output rounding.
"""

from __future__ import annotations

import itertools

import pytest
import torch
from test_glossy_op import inputs as glossy_inputs
from test_glossy_op import op_args as glossy_args

import torchsat
from torchsat import _func
from torchsat import envmap as E
from torchsat.ops import generic_name

ops = torch.ops.torchsat
F64 = torch.float64
# every mode, and the two aliases on the side
BORDERS = ["zeros", "normalize", "replicate", "reflect", "symmetric", "circular"]

PUBLIC = [
    "sat",
    "sat.out",
    "_sat_backward",
    "box_sample",
    "_box_sample_backward",
    "box_filter",
    "_box_filter_with_derivs",
    "_box_filter_backward",
    "_glossy_lookup",
    "_glossy_lookup_backward",
]
TWINS = ["box_sample", "_box_sample_backward", "box_filter", "_box_filter_with_derivs", "_box_filter_backward",
         "_glossy_lookup", "_glossy_lookup_backward"]  # fmt: skip


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def assert_match(got: torch.Tensor, ref: torch.Tensor, scale: float = 1.0) -> None:
    """Same shape, dtype and non-finite positions; values within the dtype's tolerance, relative to
    ``scale`` (the table's magnitude) or the largest finite value of ``ref``, whichever is larger."""
    assert got.shape == ref.shape and got.dtype == ref.dtype, (got.shape, got.dtype, ref.shape, ref.dtype)
    finite = ref[torch.isfinite(ref)]
    scale = max(scale, finite.abs().max().item() if finite.numel() else 0.0)
    if ref.dtype == F64:
        tol = 1e-12 * max(scale, 1.0)
    elif ref.dtype == torch.float32:
        tol = 3e-7 * max(scale, 1.0)
    else:
        tol = {torch.float16: 2e-3, torch.bfloat16: 1.6e-2}[ref.dtype] * max(scale, 1.0)
    torch.testing.assert_close(got, ref, rtol=tol, atol=tol, equal_nan=True)


# ------------------------------------------------------------------------------ dispatcher
@pytest.mark.parametrize("key", ["CPU", "CUDA", "MPS", "XPU"])
@pytest.mark.parametrize("op", PUBLIC)
def test_every_public_op_has_a_kernel_for_every_device(op: str, key: str) -> None:
    assert torch._C._dispatch_has_kernel_for_dispatch_key(f"torchsat::{op}", key)


@pytest.mark.parametrize("key", ["CPU", "CUDA", "MPS", "XPU", "Meta"])
@pytest.mark.parametrize("op", TWINS)
def test_generic_twins_are_registered(op: str, key: str) -> None:
    assert torch._C._dispatch_has_kernel_for_dispatch_key(f"torchsat::{generic_name(op)}", key)
    native = getattr(ops, op).default._schema
    twin = getattr(ops, generic_name(op)).default._schema
    assert [(a.name, str(a.type)) for a in native.arguments] == [(a.name, str(a.type)) for a in twin.arguments]
    assert [str(r.type) for r in native.returns] == [str(r.type) for r in twin.returns]


# ------------------------------------------------------------------------------ box_sample
def sample_inputs(seed: int, n: int, c: int, h: int, w: int, ho: int, wo: int, *, raw_table: bool = False):
    """A table (of a random image, or random entries), centres inside, across and far outside the
    image (plus a NaN), half sizes from 0 to wider than the image."""
    g = gen(seed)
    img = torch.rand(n, c, h, w, dtype=F64, generator=g)
    table = torch.rand(n, c, h + 1, w + 1, dtype=F64, generator=g) * 5 if raw_table else torchsat.sat(img)
    grid = (torch.rand(n, ho, wo, 2, dtype=F64, generator=g) * 2 - 1) * 1.6
    half = torch.rand(n, ho, wo, 2, dtype=F64, generator=g) * 0.6
    if ho * wo >= 8:
        flat_g, flat_h = grid.view(n, -1, 2), half.view(n, -1, 2)
        flat_h[:, 0] = 0.0  # r = 0: the pixel containing the centre
        flat_h[:, 1, 0] = 0.0
        flat_h[:, 2] = 7.5  # wider than the image
        flat_g[:, 3] = torch.tensor([123.4, -57.9], dtype=F64)  # far outside
        flat_g[:, 4, 1] = float("nan")
        flat_h[:, 5] = 1e13  # clamped under replicate/reflect/wrap
        flat_g[:, 6] = torch.tensor([-1.0, 1.0], dtype=F64)  # exactly on the edges
    return table, grid, half


SAMPLE_SHAPES = [(2, 3, 5, 7, 4, 6), (1, 1, 1, 1, 3, 3), (1, 2, 9, 4, 1, 1), (1, 2, 4, 4, 0, 3), (2, 1, 6, 5, 5, 5)]


@pytest.mark.parametrize("border", BORDERS)
@pytest.mark.parametrize("shape", SAMPLE_SHAPES)
@pytest.mark.parametrize("raw_table", [False, True])
def test_box_sample_matches_cpu(border: str, shape: tuple, raw_table: bool) -> None:
    table, grid, half = sample_inputs(sum(shape) + len(border), *shape, raw_table=raw_table)
    scale = table.abs().max().item() if table.numel() else 1.0
    ref = ops.box_sample(table, grid, half, border)
    assert_match(ops._box_sample_generic(table, grid, half, border), ref, scale)
    g = torch.randn(ref.shape, dtype=F64, generator=gen(1))
    for mask in ([True, True, True], [True, False, False], [False, True, False], [False, False, True]):
        for got, exp in zip(
            ops._box_sample_backward_generic(g, table, grid, half, border, mask),
            ops._box_sample_backward(g, table, grid, half, border, mask),
        ):
            assert_match(got, exp, scale * max(shape[2:4]))


@pytest.mark.parametrize("border", ["zero", "wrap", "reflect"])
def test_box_sample_dtypes_strides_and_broadcast_half(border: str) -> None:
    table, grid, half = sample_inputs(3, 2, 3, 6, 8, 5, 4)
    scale = table.abs().max().item()
    for tdt, gdt in itertools.product([torch.float32, F64], [torch.float32, F64]):
        t = table.to(tdt).transpose(2, 3).contiguous().transpose(2, 3)  # channels-last-like strides
        gr = grid.to(gdt).transpose(1, 2).contiguous().transpose(1, 2)
        for h in (half.to(gdt), torch.tensor(0.3, dtype=gdt), half[:, :1, :1].to(gdt)):
            assert_match(ops._box_sample_generic(t, gr, h, border), ops.box_sample(t, gr, h, border), scale)


def test_box_sample_chunks() -> None:
    # more lookups than one chunk (2^16 / (N C) output positions)
    table, grid, half = sample_inputs(5, 2, 4, 7, 9, 200, 200)
    assert_match(ops._box_sample_generic(table, grid, half, "reflect"), ops.box_sample(table, grid, half, "reflect"),
                 table.abs().max().item())  # fmt: skip


# ------------------------------------------------------------------------------ box_filter
def radius_kinds(n: int, c: int, h: int, w: int, g: torch.Generator) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
    """(radius_y, radius_x) of every kind: a number, per plane, per pixel (shared by the channels
    and not), a pair of maps, r = 0 and radii wider than the image."""
    pix = torch.rand(n, 1, h, w, dtype=F64, generator=g) * (max(h, w) + 2)
    pix.view(-1)[:: max(1, pix.numel() // 5)] = 0.0
    full = torch.rand(n, c, h, w, dtype=F64, generator=g) * 3
    plane = torch.rand(n, c, 1, 1, dtype=F64, generator=g) * 4
    return {
        "scalar": (torch.tensor(1.7, dtype=F64),) * 2,
        "zero": (torch.tensor(0.0, dtype=F64),) * 2,
        "wide": (torch.tensor(2.5 * max(h, w), dtype=F64),) * 2,
        "plane": (plane, plane),
        "plane pair": (plane, plane.flip(1) + 0.25),
        "pixel shared": (pix, pix),
        "pixel full": (full, full),
        "pixel pair": (pix, full),
        "mixed": (torch.tensor(0.5, dtype=F64), pix),
    }


FILTER_SHAPES = [(2, 3, 7, 5), (1, 1, 1, 1), (1, 2, 1, 6), (1, 2, 9, 1), (1, 2, 0, 4)]
KINDS = list(radius_kinds(1, 1, 2, 2, gen(0)))


@pytest.mark.parametrize("border", BORDERS)
@pytest.mark.parametrize("shape", FILTER_SHAPES)
@pytest.mark.parametrize("kind", KINDS)
def test_box_filter_matches_cpu(border: str, shape: tuple, kind: str) -> None:
    g = gen(sum(shape) * 7 + len(border) + len(kind))
    x = torch.rand(shape, dtype=F64, generator=g) * 2 - 0.5
    ry, rx = radius_kinds(*shape, g)[kind]
    scale = shape[2] * shape[3] * 1.5
    ref = ops.box_filter(x, ry, rx, border)
    assert_match(ops._box_filter_generic(x, ry, rx, border), ref, scale)
    gr = torch.randn(shape, dtype=F64, generator=g)
    for mask in ([True, True, True], [True, False, False], [False, True, True]):
        for got, exp in zip(
            ops._box_filter_backward_generic(gr, x, ry, rx, border, mask),
            ops._box_filter_backward(gr, x, ry, rx, border, mask),
        ):
            assert_match(got, exp, scale * max(shape[2:]))
    # only the image gradient: the output gradient stands in for the input
    assert_match(
        ops._box_filter_backward_generic(gr, None, ry, rx, border, [True, False, False])[0],
        ops._box_filter_backward(gr, None, ry, rx, border, [True, False, False])[0],
        scale,
    )
    for rxo in (rx, None):
        ryo = ry if rxo is not None else rx
        got = ops._box_filter_with_derivs_generic(x, ryo.expand(shape), rxo, border)
        exp = ops._box_filter_with_derivs(x, ryo.expand(shape), rxo, border)
        for a, b in zip(got, exp):
            assert_match(a, b, scale * max(shape[2:]))


@pytest.mark.parametrize("border", BORDERS)
def test_tiny_radii_match_cpu(border: str) -> None:
    # radii below a float64 step of the centre, and every r < 0.5: the pixel, zero radius gradient
    g = gen(len(border) + 90)
    x = torch.rand(1, 2, 4, 5, dtype=F64, generator=g)
    tiny = torch.tensor([0.0, 1e-300, 1e-20, 1e-17, 1e-12, 0.25, 0.4999999, 0.5], dtype=F64)
    r = tiny[torch.randint(len(tiny), (1, 1, 4, 5), generator=g)]
    for ry, rx in ((r, r), (torch.tensor(1e-20, dtype=F64), r), (r, torch.tensor(0.5, dtype=F64))):
        out = ops._box_filter_generic(x, ry, rx, border)
        assert torch.isfinite(out).all()
        assert_match(out, ops.box_filter(x, ry, rx, border), 1.0)
        gr = torch.randn(x.shape, dtype=F64, generator=g)
        for got, exp in zip(
            ops._box_filter_backward_generic(gr, x, ry, rx, border, [True, True, True]),
            ops._box_filter_backward(gr, x, ry, rx, border, [True, True, True]),
        ):
            assert torch.isfinite(got).all()
            assert_match(got, exp, 20.0)
    table = torchsat.sat(x, dtype=F64)
    grid = torch.rand(1, 3, 4, 2, dtype=F64, generator=g) * 2 - 1
    half = torch.tensor([0.0, 1e-17, 1e-300], dtype=F64).view(1, 3, 1, 1).expand(1, 3, 4, 2)
    got = ops._box_sample_generic(table, grid, half, border)
    assert torch.isfinite(got).all()
    assert_match(got, ops.box_sample(table, grid, half, border), 1.0)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float16, torch.bfloat16])
@pytest.mark.parametrize("kind", ["scalar", "plane", "pixel shared", "pixel pair"])
def test_box_filter_dtypes(dtype: torch.dtype, kind: str) -> None:
    g = gen(11)
    x = torch.rand(2, 3, 8, 11, generator=g).to(dtype)
    ry, rx = radius_kinds(2, 3, 8, 11, g)[kind]
    for r_dtype in (torch.float32, F64):
        args = (x, ry.to(r_dtype), rx.to(r_dtype), "reflect")
        assert_match(ops._box_filter_generic(*args), ops.box_filter(*args))
        got = ops._box_filter_with_derivs_generic(*args[:3], "reflect")
        exp = ops._box_filter_with_derivs(*args[:3], "reflect")
        for a, b in zip(got, exp):
            assert_match(a, b, 20.0)


def test_box_filter_strides_and_channels_last() -> None:
    g = gen(12)
    x = torch.rand(2, 3, 9, 10, dtype=F64, generator=g)
    pix = torch.rand(2, 1, 10, 10, dtype=F64, generator=g) * 4
    for xx in (x.to(memory_format=torch.channels_last), x.transpose(2, 3), x[:, :, ::2, 1::3]):
        r = pix[..., : xx.shape[-2], : xx.shape[-1]].transpose(-1, -2).contiguous().transpose(-1, -2)
        for border in BORDERS:
            ref = ops.box_filter(xx, r, r, border)
            out = ops._box_filter_generic(xx, r, r, border)
            # both keep a channels-last image's layout; other strides give contiguous results
            assert out.stride() == ref.stride()
            assert out.is_contiguous(memory_format=_func.memory_format(xx))
            assert_match(out, ref, 150.0)


@pytest.mark.parametrize("border", BORDERS)
def test_box_filter_leading_dims_and_2d(border: str) -> None:
    g = gen(13)
    x5 = torch.rand(2, 2, 3, 6, 7, dtype=F64, generator=g)
    r5 = torch.rand(2, 1, 3, 6, 7, dtype=F64, generator=g) * 3
    assert_match(ops._box_filter_generic(x5, r5, r5, border), ops.box_filter(x5, r5, r5, border), 60.0)
    x2 = torch.rand(5, 4, dtype=F64, generator=g)
    r = torch.tensor(1.25, dtype=F64)
    assert_match(ops._box_filter_generic(x2, r, r, border), ops.box_filter(x2, r, r, border), 30.0)


@pytest.mark.parametrize("border", BORDERS)
def test_box_filter_table_dtype_and_offset(border: str) -> None:
    g = gen(14)
    x = torch.rand(2, 2, 10, 9, generator=g) + 3
    pix = torch.rand(2, 1, 10, 9, generator=g) * 5
    off = torch.rand(2, 2, 1, 1, dtype=F64, generator=g) + 3
    for ry, rx in ((pix, pix), (torch.tensor(2.0), pix), (torch.tensor(1.5), torch.tensor(3.0))):
        for tdt, o in ((torch.float32, None), (None, off), (torch.float32, off), (torch.float32, off[:1, :1])):
            assert_match(ops._box_filter_generic(x, ry, rx, border, tdt, o), ops.box_filter(x, ry, rx, border, tdt, o))


@pytest.mark.parametrize("border", BORDERS)
@pytest.mark.parametrize("kind", ["scalar", "plane", "pixel shared", "pixel pair", "wide"])
def test_box_filter_nonfinite_locality(border: str, kind: str) -> None:
    g = gen(15 + len(kind))
    x = torch.rand(1, 2, 9, 8, dtype=F64, generator=g)
    x[0, 0, 2, 3] = float("nan")
    x[0, 1, 6, 1] = float("inf")
    x[0, 1, 7, 6] = -float("inf")
    x[0, 0, 8, 7] = float("inf")
    ry, rx = radius_kinds(1, 2, 9, 8, g)[kind]
    ref = ops.box_filter(x, ry, rx, border)
    got = ops._box_filter_generic(x, ry, rx, border)
    assert torch.equal(got.isnan(), ref.isnan()) and torch.equal(got.isinf(), ref.isinf())
    assert_match(got, ref, 100.0)
    gr = torch.randn(x.shape, dtype=F64, generator=g)
    for a, b in zip(
        ops._box_filter_backward_generic(gr, x, ry, rx, border, [True, True, True]),
        ops._box_filter_backward(gr, x, ry, rx, border, [True, True, True]),
    ):
        assert_match(a, b, 1000.0)


def test_box_filter_chunks() -> None:
    # more rows than one chunk (2^16 pixels of the shared radius map per chunk)
    g = gen(16)
    x = torch.rand(1, 2, 700, 400, dtype=F64, generator=g)
    r = torch.rand(1, 1, 700, 400, dtype=F64, generator=g) * 6
    scale = 700 * 400.0
    assert_match(ops._box_filter_generic(x, r, r, "wrap"), ops.box_filter(x, r, r, "wrap"), scale)
    plane = torch.tensor([[[[2.5]], [[30.0]]]], dtype=F64)
    x = torch.rand(1, 2, 1100, 300, dtype=F64, generator=g)
    assert_match(ops._box_filter_generic(x, plane, plane, "reflect"), ops.box_filter(x, plane, plane, "reflect"),
                 1100 * 300.0)  # fmt: skip


@pytest.mark.parametrize("border", ["zeros", "normalize"])
def test_box_filter_bilinear_chunks_and_threads(border: str) -> None:
    # per-pixel radii under zero/normalize borders read each corner as the table's bilinear
    # interpolation, in chunks of 2^16 values of every plane spread over the threads: many chunks,
    # a batch, per-channel and shared maps, r = 0 and tiny radii, boxes wider than the image, float32
    # tables, tiles, many planes, the image gradient; every thread count gives the same bits
    g = gen(17)
    x = torch.rand(2, 3, 150, 301, dtype=F64, generator=g) * 2 - 0.5
    shared = torch.rand(2, 1, 150, 301, dtype=F64, generator=g) * 9
    full = torch.rand(2, 3, 150, 301, dtype=F64, generator=g) * 9
    full[0, 1, :5] = 0.0
    full[1, 2, 7:9] = 1e-20
    full[1, 0, 100:] = 400.0
    scale = 150 * 301 * 1.5
    before = torch.get_num_threads()
    try:
        for ry, rx in ((shared, shared), (full, shared), (shared, torch.tensor(700.0, dtype=F64))):
            ref = ops.box_filter(x, ry, rx, border)
            outs = []
            for threads in (1, 2):
                torch.set_num_threads(threads)
                outs.append(ops._box_filter_generic(x, ry, rx, border))
            assert_match(outs[0], ref, scale)
            assert torch.equal(outs[0], outs[1])
        x32, r32 = x.float(), shared.float()
        for tdt in (None, torch.float32):
            ref = ops.box_filter(x32, r32, r32, border, tdt)
            assert_match(ops._box_filter_generic(x32, r32, r32, border, tdt), ref, scale)
        # tiles of 256 columns (and a narrower last one), and more planes than are read one by one
        for shape in ((1, 2, 40, 600), (6, 3, 9, 11)):
            xs = torch.rand(shape, dtype=F64, generator=g)
            rs = torch.rand(shape, dtype=F64, generator=g) * 12
            ref = ops.box_filter(xs, rs, rs[:, :1], border)
            for threads in (1, 2):
                torch.set_num_threads(threads)
                assert_match(ops._box_filter_generic(xs, rs, rs[:, :1], border), ref, shape[2] * shape[3] * 1.5)
            gr = torch.randn(shape, dtype=F64, generator=g)
            got = ops._box_filter_backward_generic(gr, xs, rs, rs[:, :1], border, [True, False, False])[0]
            exp = ops._box_filter_backward(gr, xs, rs, rs[:, :1], border, [True, False, False])[0]
            assert_match(got, exp, shape[2] * shape[3] * 1.5)
    finally:
        torch.set_num_threads(before)


# ------------------------------------------------------------------------------ glossy
@pytest.mark.parametrize("boxes", [1, 2, 3])
@pytest.mark.parametrize("margin", [0.25, 0.0])
@pytest.mark.parametrize("c", [1, 3, 4, 9])
def test_glossy_matches_cpu(boxes: int, margin: float, c: int) -> None:
    faces, d, n = glossy_inputs(2, c, 10, 120, seed=c * 10 + boxes)
    sa, scalars = glossy_args(10, margin, boxes)
    view = torch.nn.functional.normalize(torch.randn(2, 1, 3, dtype=F64, generator=gen(c)), dim=-1)
    for v in (None, view, view.expand(2, 120, 3).contiguous()):
        out, table = ops._glossy_lookup(faces, sa, d, n, *scalars, v)
        gout, gtable = ops._glossy_lookup_generic(faces, sa, d, n, *scalars, v)
        assert_match(gtable, table, table.abs().max().item())
        assert_match(gout, out, 4.0)
        g = torch.randn(out.shape, dtype=F64, generator=gen(2))
        for mask in ([True, True, True], [True, False, False], [False, True, False]):
            got = ops._glossy_lookup_backward_generic(g, faces, table, sa, d, n, *scalars, v, mask)
            exp = ops._glossy_lookup_backward(g, faces, table, sa, d, n, *scalars, v, mask)
            for a, b in zip(got, exp):
                assert_match(a, b, 1e3)


@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_glossy_dtypes_nan_and_chunks(dtype: torch.dtype) -> None:
    # more directions than one chunk; a NaN direction and a NaN exponent
    faces, d, n = glossy_inputs(1, 3, 12, 5000, seed=21, dtype=dtype)
    d[0, 7, 1] = float("nan")
    n[0, 9] = float("nan")
    sa, scalars = glossy_args(12, 0.25, 2)
    out, table = ops._glossy_lookup(faces, sa, d, n, *scalars)
    gout, _ = ops._glossy_lookup_generic(faces, sa, d, n, *scalars)
    assert gout[0, :, 7].isnan().all() and gout[0, :, 9].isnan().all()
    assert_match(gout, out, 4.0)
    g = torch.randn(out.shape, dtype=F64, generator=gen(5)).to(dtype)
    for a, b in zip(
        ops._glossy_lookup_backward_generic(g, faces, table, sa, d, n, *scalars, None, [True, True, True]),
        ops._glossy_lookup_backward(g, faces, table, sa, d, n, *scalars, None, [True, True, True]),
    ):
        assert_match(a, b, 1e3 if dtype == F64 else 1e4)


def test_glossy_empty() -> None:
    sa, scalars = glossy_args(4, 0.25, 1)
    for n_batch, p in ((0, 5), (1, 0)):
        faces = torch.rand(n_batch, 2, 3, 4, 4, dtype=F64)
        d = torch.randn(n_batch, p, 3, dtype=F64)
        n = torch.ones(n_batch, p, dtype=F64)
        got, exp = ops._glossy_lookup_generic(faces, sa, d, n, *scalars), ops._glossy_lookup(faces, sa, d, n, *scalars)
        assert got[0].shape == exp[0].shape and got[1].shape == exp[1].shape
        g = torch.zeros(exp[0].shape, dtype=F64)
        for a, b in zip(
            ops._glossy_lookup_backward_generic(g, faces, exp[1], sa, d, n, *scalars, None, [True, True, True]),
            ops._glossy_lookup_backward(g, faces, exp[1], sa, d, n, *scalars, None, [True, True, True]),
        ):
            assert a.shape == b.shape and a.dtype == b.dtype
            assert_match(a, b)


def test_glossy_lookup_off_cpu_uses_the_operator() -> None:
    # on the meta device (no values) envmap.glossy_lookup takes the off-CPU path: the operator
    # (whose CUDA/MPS/XPU kernel is the generic one), not the tensor-op composite
    faces = torch.empty(1, 2, 3, 8, 8, device="meta")
    d = torch.empty(1, 4, 5, 3, device="meta")
    out = E.glossy_lookup(faces, d, 50.0)
    assert out.shape == (1, 3, 4, 5) and out.device.type == "meta"
    normals = torch.empty(1, 4, 5, 3, device="meta")
    assert E.render_glossy(faces, normals, torch.empty(3, device="meta"), 20.0).shape == (1, 3, 4, 5)


# ------------------------------------------------------------------------------ errors
def _bad_calls() -> list[tuple[str, str, tuple]]:
    t = torchsat.sat(torch.rand(1, 2, 4, 5, dtype=F64))
    grid = torch.zeros(1, 3, 3, 2, dtype=F64)
    half = torch.full((1, 3, 3, 2), 0.2, dtype=F64)
    x = torch.rand(1, 2, 4, 5, dtype=F64)
    r = torch.full((1, 1, 4, 5), 1.5, dtype=F64)
    g = torch.ones(1, 2, 3, 3, dtype=F64)
    faces, d, n = glossy_inputs(1, 3, 6, 10, seed=1)
    sa, sc = glossy_args(6, 0.25, 1)
    table = ops._glossy_lookup(faces, sa, d, n, *sc)[1]
    neg = r.clone()
    neg[0, 0, 1, 2] = -0.5
    nanr = r.clone()
    nanr[0, 0, 0, 0] = float("nan")
    return [
        ("box_sample", "border", (t, grid, half, "mirror")),
        ("box_sample", "table dtype", (t.int(), grid, half, "zero")),
        ("box_sample", "table dim", (t[0], grid, half, "zero")),
        ("box_sample", "grid shape", (t, grid[..., :1], half, "zero")),
        ("box_sample", "half dtype", (t, grid, half.float(), "zero")),
        ("box_sample", "half negative", (t, grid, -half, "zero")),
        ("box_sample", "half nan", (t, grid, half * float("nan"), "zero")),
        ("box_sample", "batch", (t, torch.zeros(2, 3, 3, 2, dtype=F64), half[:1], "zero")),
        ("box_sample", "half shape", (t, grid, half[..., :1, :1, :].expand(1, 3, 3, 2).reshape(3, 3, 2, 1), "zero")),
        ("box_sample", "empty image", (torchsat.sat(torch.rand(1, 2, 0, 5, dtype=F64)), grid, half, "zero")),
        ("_box_sample_backward", "grad shape", (g[:, :1], t, grid, half, "zero", [True, True, True])),
        ("box_filter", "border", (x, r, r, "mirror", None, None)),
        ("box_filter", "input dtype", (x.int(), r, r, "zero", None, None)),
        ("box_filter", "input dim", (x[0, 0, 0], r, r, "zero", None, None)),
        ("box_filter", "radius shape", (x, r[..., :2], r, "zero", None, None)),
        ("box_filter", "radius negative", (x, neg, r, "zero", None, None)),
        ("box_filter", "radius_x nan", (x, r, nanr, "zero", None, None)),
        ("box_filter", "radius dtype", (x, r.long(), r, "zero", None, None)),
        ("box_filter", "table dtype", (x, r, r, "zero", torch.float16, None)),
        ("box_filter", "offset shape", (x, r, r, "zero", None, torch.zeros(3))),
        ("box_filter", "offset nan", (x, r, r, "zero", None, torch.tensor(float("nan")))),
        ("_box_filter_with_derivs", "radius negative", (x, neg, None, "zero")),
        ("_box_filter_backward", "no input", (x, None, r, r, "zero", [True, True, False])),
        ("_box_filter_backward", "grad shape", (x[..., :3], x, r, r, "zero", [True, True, False])),
        ("_box_filter_backward", "deriv_x alone", (x, x, r, r, "zero", [True, True, False], None, x)),
        ("_box_filter_backward", "deriv shape", (x, x, r, r, "zero", [True, True, False], x[..., :2], None)),
        ("_glossy_lookup", "faces shape", (faces[:, :1], sa, d, n, *sc)),
        ("_glossy_lookup", "solid angle", (faces, sa.float(), d, n, *sc)),
        ("_glossy_lookup", "exponent dtype", (faces, sa, d, n.float(), *sc)),
        ("_glossy_lookup", "widths", (faces, sa, d, n, *sc[:5], [1.0, 2.0], [1.0])),
        ("_glossy_lookup", "view shape", (faces, sa, d, n, *sc, torch.zeros(1, 2, 3, dtype=F64))),
        ("_glossy_lookup_backward", "table", (torch.ones(1, 3, 10, dtype=F64), faces, table[..., :2], sa, d, n, *sc,
                                              None, [True, True, True])),  # fmt: skip
        ("_glossy_lookup_backward", "grad", (torch.ones(1, 3, 9, dtype=F64), faces, table, sa, d, n, *sc, None,
                                             [True, True, True])),  # fmt: skip
    ]


@pytest.mark.parametrize("op,what,args", _bad_calls(), ids=lambda v: v if isinstance(v, str) else "")
def test_same_errors(op: str, what: str, args: tuple) -> None:
    with pytest.raises(RuntimeError) as native:
        getattr(ops, op)(*args)
    with pytest.raises(RuntimeError) as twin:
        getattr(ops, generic_name(op))(*args)
    first = str(native.value).splitlines()[0]
    assert str(twin.value).splitlines()[0] == first


# ------------------------------------------------------------------------------ autograd, opcheck, compile
def test_gradcheck_box_sample_generic() -> None:
    table, grid, half = sample_inputs(31, 1, 2, 4, 5, 2, 3)
    grid = grid.clamp(-0.9, 0.9)
    half = half.clamp(min=0.05)
    leaves = [v.clone().requires_grad_() for v in (table, grid, half)]
    for border in BORDERS:
        assert torch.autograd.gradcheck(lambda t, gr, h, b=border: ops._box_sample_generic(t, gr, h, b), leaves)
    assert torch.autograd.gradgradcheck(
        lambda t: ops._box_sample_generic(t, grid, half, "reflect"), [leaves[0]]
    )


def test_gradcheck_box_filter_generic() -> None:
    g = gen(32)
    x = torch.rand(1, 2, 5, 6, dtype=F64, generator=g).requires_grad_()
    pix = (torch.rand(1, 1, 5, 6, dtype=F64, generator=g) * 2 + 0.3).requires_grad_()
    plane = (torch.rand(1, 2, 1, 1, dtype=F64, generator=g) * 2 + 0.3).requires_grad_()
    for border in BORDERS:
        for ry, rx in ((pix, plane), (plane, plane)):
            assert torch.autograd.gradcheck(
                lambda a, b, c, bd=border: ops._box_filter_generic(a, b, c, bd), [x, ry, rx]
            )
        assert torch.autograd.gradcheck(
            lambda a, b, bd=border: ops._box_filter_with_derivs_generic(a, b, None, bd)[0], [x, pix]
        )
    assert torch.autograd.gradgradcheck(lambda a: ops._box_filter_generic(a, pix, plane, "wrap"), [x])


def test_gradcheck_glossy_generic() -> None:
    faces, d, n = glossy_inputs(1, 2, 5, 12, seed=5, band=0.15, special=False)
    n = n.clamp(max=300.0)
    sa, scalars = glossy_args(5, 0.25, 2)
    leaves = [t.clone().requires_grad_() for t in (faces, d, n)]
    assert torch.autograd.gradcheck(lambda f, dd, nn: ops._glossy_lookup_generic(f, sa, dd, nn, *scalars)[0], leaves)


def test_opcheck_generic_ops() -> None:
    table, grid, half = sample_inputs(41, 1, 2, 4, 5, 2, 3)
    for mask in ((True, False, False), (True, True, True)):
        args = [v.clone().requires_grad_(m) for v, m in zip((table, grid, half), mask)]
        torch.library.opcheck(ops._box_sample_generic.default, (*args, "wrap"))
    g = torch.randn(1, 2, 2, 3, dtype=F64)
    torch.library.opcheck(ops._box_sample_backward_generic.default, (g, table, grid, half, "zero", [True, True, True]))
    x = torch.rand(1, 2, 5, 6, dtype=F64)
    pix = torch.rand(1, 1, 5, 6, dtype=F64) * 3
    plane = torch.rand(2, 1, 1, dtype=F64) * 3
    for req in ((True, False, False), (False, True, False), (True, True, True)):
        args = [v.clone().requires_grad_(m) for v, m in zip((x, pix, plane), req)]
        torch.library.opcheck(ops._box_filter_generic.default, (*args, "reflect"))
    torch.library.opcheck(ops._box_filter_with_derivs_generic.default, (x, pix.clone().requires_grad_(), None, "zero"))
    g = torch.rand(1, 2, 5, 6, dtype=F64)
    torch.library.opcheck(ops._box_filter_backward_generic.default, (g, x, pix, plane, "wrap", [True, True, True]))
    # the image path is twice differentiable
    torch.library.opcheck(
        ops._box_filter_backward_generic.default, (g.requires_grad_(), x, pix, plane, "wrap", [True, False, False])
    )
    faces, d, n = glossy_inputs(1, 3, 6, 20, seed=9)
    sa, scalars = glossy_args(6, 0.25, 1)
    torch.library.opcheck(ops._glossy_lookup_generic.default, (faces.clone().requires_grad_(), sa, d, n, *scalars))
    out, table = ops._glossy_lookup_generic(faces, sa, d, n, *scalars)
    torch.library.opcheck(
        ops._glossy_lookup_backward_generic.default,
        (torch.randn_like(out), faces, table, sa, d, n, *scalars, None, [True, True, True]),
    )


def test_compile_generic_matches_eager() -> None:
    x = torch.rand(1, 3, 12, 10, dtype=F64)
    pix = torch.rand(1, 1, 12, 10, dtype=F64) * 4
    faces, d, n = glossy_inputs(1, 3, 6, 20, seed=9)
    sa, scalars = glossy_args(6, 0.25, 1)

    def f(x, pix, faces, d, n):  # noqa: ANN001, ANN202
        y = ops._box_filter_generic(x, pix, pix, "reflect")
        table = torchsat.sat(y)
        grid = torch.zeros(1, 2, 2, 2, dtype=F64)
        s = ops._box_sample_generic(table, grid, pix[:1, 0, :2, :2, None].expand(1, 2, 2, 2), "zero")
        return s, ops._glossy_lookup_generic(faces, sa, d, n, *scalars)[0]

    # aot_eager: capture, fake kernels and AOT autograd; Inductor runs every op in test_nn/test_func
    cf = torch.compile(f, fullgraph=True, backend="aot_eager")
    for a, b in zip(cf(x, pix, faces, d, n), f(x, pix, faces, d, n)):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
