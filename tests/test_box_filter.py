"""Tests for ``torchsat.box_filter`` against float64 brute force and ``scipy.ndimage.uniform_filter``."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.ndimage as ndi
import torch
from _util import TOLERANCES, assert_deterministic, capture_calls
from reference import BORDERS, box_filter_ref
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
def test_per_pixel_fractional_vs_reference(border: str, gen: torch.Generator) -> None:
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
def test_boxes_larger_than_image(border: str, gen: torch.Generator) -> None:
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
@pytest.mark.parametrize("shape", [(1, 1), (1, 9), (9, 1), (2, 7), (5, 13, 6), (2, 3, 2, 5, 4)], ids=str)
def test_shapes(border: str, shape: tuple[int, ...], gen: torch.Generator) -> None:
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
def test_dtypes(dtype: torch.dtype, border: str, gen: torch.Generator) -> None:
    x = torch.rand(2, 3, 10, 12, generator=gen).to(dtype)
    r = fractional_radii((1, 3, 10, 12), gen, 0, 4)
    out = torchsat.box_filter(x, r.to(dtype) if dtype != torch.float64 else r, border=border)
    assert out.dtype == dtype and out.shape == x.shape
    # The reference sees the same (rounded) input and radii values.
    rr = r.to(dtype).double()
    rtol, atol = TOLERANCES[dtype]
    torch.testing.assert_close(out.double(), box_filter_ref(x, rr, rr, border), rtol=rtol, atol=atol)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16], ids=str)
def test_half_precision_gradients(dtype: torch.dtype, gen: torch.Generator) -> None:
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
def test_strides_and_layouts(border: str, gen: torch.Generator) -> None:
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


def test_radius_forms(gen: torch.Generator) -> None:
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
def test_radius_zero(border: str, gen: torch.Generator) -> None:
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


def test_radius_zero_gradient(gen: torch.Generator) -> None:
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
def test_gradcheck_input_and_radius(border: str, gen: torch.Generator) -> None:
    x = torch.rand(1, 1, 3, 4, generator=gen, dtype=torch.float64, requires_grad=True)
    ry = fractional_radii((1, 1, 3, 4), gen, 0, 4).requires_grad_()
    rx = fractional_radii((1, 1, 3, 4), gen, 0, 4).requires_grad_()
    assert gradcheck(lambda a, b, c: torchsat.box_filter(a, (b, c), border=border), (x, ry, rx))
    # Isotropic radius tensor (the same tensor on both axes), bigger image: fast mode.
    x = torch.rand(1, 2, 4, 5, generator=gen, dtype=torch.float64, requires_grad=True)
    r = fractional_radii((1, 2, 4, 5), gen, 0, 4).requires_grad_()
    assert gradcheck(lambda a, b: torchsat.box_filter(a, b, border=border), (x, r), fast_mode=True)


def test_gradcheck_broadcast_radius(gen: torch.Generator) -> None:
    x = torch.rand(2, 2, 4, 3, generator=gen, dtype=torch.float64, requires_grad=True)
    per_channel = fractional_radii((2, 1, 1), gen).requires_grad_()
    per_pixel = fractional_radii((4, 3), gen).requires_grad_()
    assert gradcheck(lambda a, b, c: torchsat.box_filter(a, (b, c), border="reflect"), (x, per_channel, per_pixel))
    assert gradcheck(lambda b: torchsat.box_filter(x.detach(), (b, 1.3)), (per_channel,))


@pytest.mark.parametrize("border", BORDERS)
def test_gradgradcheck_input(border: str, gen: torch.Generator) -> None:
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
def test_determinism(gen: torch.Generator) -> None:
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


def test_compile(gen: torch.Generator) -> None:
    torch._dynamo.reset()

    def f(x: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
        return torchsat.box_filter(x * 2.0, (r, r + 0.5), border="reflect") - 1.0

    cf = torch.compile(f, fullgraph=True)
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
