"""box_filter's other forms: box sums (normalized=False), shifted boxes (even sizes, anchors),
integer images; against cv2, scipy, kornia and the float64 reference."""

from __future__ import annotations

import cv2
import kornia
import numpy as np
import pytest
import scipy.ndimage as ndi
import torch
from reference import BORDERS, box_mean_ref
from test_borders import CV2, KORNIA, SCIPY

import torchsat

ERRORS = (RuntimeError, ValueError, TypeError)


def shifted_ref(x: torch.Tensor, ry, rx, sy, sx, border: str) -> torch.Tensor:
    """Per-plane loop over box_mean_ref with centres (i + 0.5 + sy, j + 0.5 + sx)."""
    shape = x.shape
    h, w = shape[-2:]

    def full(v):
        return torch.as_tensor(v, dtype=torch.float64).expand(shape).reshape(-1, h, w)

    planes, ry, rx, sy, sx = x.double().reshape(-1, h, w), full(ry), full(rx), full(sy), full(sx)
    out = torch.empty_like(planes)
    for p in range(planes.shape[0]):
        for i in range(h):
            for j in range(w):
                cy, cx = i + 0.5 + float(sy[p, i, j]), j + 0.5 + float(sx[p, i, j])
                out[p, i, j] = box_mean_ref(planes[p], cy, cx, float(ry[p, i, j]), float(rx[p, i, j]), border)
    return out.reshape(shape)


# ----------------------------------------------------------------------------- sums


@pytest.mark.parametrize("border", list(CV2))
@pytest.mark.parametrize("size", [(1, 1), (3, 3), (5, 2), (4, 6)], ids=str)
def test_cv2_unnormalized_with_anchor(border: str, size: tuple[int, int], gen: torch.Generator) -> None:
    """cv2.boxFilter(normalize=False) with its default and with explicit anchors, even sizes too."""
    x = torch.rand(7, 9, generator=gen, dtype=torch.float64)
    ky, kx = size
    for ay, ax in {(-1, -1), (0, 0), (ky - 1, kx - 1), (ky // 2, 0)}:
        ref = cv2.boxFilter(x.numpy(), cv2.CV_64F, (kx, ky), anchor=(ax, ay), normalize=False, borderType=CV2[border])
        ay_, ax_ = (ky // 2 if ay < 0 else ay), (kx // 2 if ax < 0 else ax)
        shift = (ky / 2 - ay_ - 0.5, kx / 2 - ax_ - 0.5)
        out = torchsat.box_filter(x, (ky / 2, kx / 2), shift=shift, border=border, normalized=False)
        torch.testing.assert_close(out, torch.from_numpy(ref), rtol=1e-12, atol=1e-12, msg=f"anchor {ay, ax}")
        mean = torchsat.box_filter(x, (ky / 2, kx / 2), shift=shift, border=border)
        torch.testing.assert_close(mean * (ky * kx), out, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("border", BORDERS)
def test_sums_are_mean_times_area(border: str, gen: torch.Generator) -> None:
    x = torch.rand(2, 3, 6, 5, generator=gen, dtype=torch.float64)
    r = torch.rand(2, 1, 6, 5, generator=gen, dtype=torch.float64) * 5
    out = torchsat.box_filter(x, r, border=border, normalized=False)
    zero_ext = "zeros" if border == "normalize" else border
    ref = torchsat.box_filter(x, r, border=zero_ext) * (2 * r) ** 2
    torch.testing.assert_close(out, ref, rtol=1e-12, atol=1e-12)


def test_sums_gradcheck(gen: torch.Generator) -> None:
    x = torch.rand(1, 2, 4, 5, generator=gen, dtype=torch.float64, requires_grad=True)
    r = (torch.rand(1, 1, 4, 5, generator=gen, dtype=torch.float64) * 3 + 0.6).requires_grad_()
    assert torch.autograd.gradcheck(lambda a, b: torchsat.box_filter(a, b, normalized=False, border="reflect"), (x, r))


# ----------------------------------------------------------------------------- shifts


@pytest.mark.parametrize("border", list(SCIPY))
@pytest.mark.parametrize("size", [2, 3, 4, 5])
@pytest.mark.parametrize("origin", [-1, 0, 1])
def test_scipy_even_sizes_and_origin(border: str, size: int, origin: int, gen: torch.Generator) -> None:
    x = torch.rand(6, 7, generator=gen, dtype=torch.float64)
    if not -(size // 2) <= origin <= (size - 1) // 2:
        pytest.skip("scipy refuses this origin for this size")
    ref = ndi.uniform_filter(x.numpy(), size, mode=SCIPY[border], cval=0.0, origin=origin)
    s = (-0.5 if size % 2 == 0 else 0.0) - origin
    out = torchsat.box_filter(x, size / 2, shift=s, border=border)
    torch.testing.assert_close(out, torch.from_numpy(ref), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("border", list(KORNIA))
@pytest.mark.parametrize("size", [(2, 2), (4, 3), (3, 6)], ids=str)
def test_kornia_even_kernels(border: str, size: tuple[int, int], gen: torch.Generator) -> None:
    x = torch.rand(1, 2, 7, 8, generator=gen, dtype=torch.float64)
    ref = kornia.filters.box_blur(x, size, border_type=KORNIA[border])
    shift = tuple(0.5 if k % 2 == 0 else 0.0 for k in size)
    out = torchsat.box_filter(x, (size[0] / 2, size[1] / 2), shift=shift, border=border)
    torch.testing.assert_close(out, ref, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("border", BORDERS)
def test_shift_maps_vs_reference(border: str, gen: torch.Generator) -> None:
    x = torch.rand(2, 2, 5, 6, generator=gen, dtype=torch.float64)
    ry = torch.rand(1, 2, 5, 6, generator=gen, dtype=torch.float64) * 4
    rx = torch.rand(2, 1, 5, 6, generator=gen, dtype=torch.float64) * 4
    sy = torch.randn(1, 1, 5, 6, generator=gen, dtype=torch.float64) * 3
    sx = torch.randn(2, 2, 1, 1, generator=gen, dtype=torch.float64) * 3
    out = torchsat.box_filter(x, (ry, rx), shift=(sy, sx), border=border)
    torch.testing.assert_close(out, shifted_ref(x, ry, rx, sy, sx, border), rtol=1e-11, atol=1e-11)
    # shift 0 is the centred filter
    torch.testing.assert_close(
        torchsat.box_filter(x, (ry, rx), shift=0.0, border=border),
        torchsat.box_filter(x, (ry, rx), border=border),
        rtol=1e-12,
        atol=1e-12,
    )


@pytest.mark.parametrize("border", ["zeros", "reflect", "circular", "normalize"])
def test_shift_gradcheck(border: str, gen: torch.Generator) -> None:
    x = torch.rand(1, 1, 4, 5, generator=gen, dtype=torch.float64, requires_grad=True)
    r = (torch.rand(1, 1, 4, 5, generator=gen, dtype=torch.float64) * 2 + 0.3).requires_grad_()
    s = (torch.randn(1, 1, 4, 5, generator=gen, dtype=torch.float64)).requires_grad_()
    assert torch.autograd.gradcheck(
        lambda a, b, c: torchsat.box_filter(a, b, shift=(c, c * 0.5), border=border), (x, r, s)
    )


def test_shift_float32_and_tiny_radius(gen: torch.Generator) -> None:
    x = torch.rand(1, 3, 6, 6, generator=gen)
    out = torchsat.box_filter(x, (1.0, 2.0), shift=0.5)
    assert out.dtype == torch.float32
    torch.testing.assert_close(out.double(), shifted_ref(x, 1.0, 2.0, 0.5, 0.5, "normalize"), rtol=1e-6, atol=1e-6)
    assert torch.equal(torchsat.box_filter(x, 1e-20, shift=0.0), x)


def test_shift_errors() -> None:
    x = torch.rand(1, 1, 4, 4)
    with pytest.raises(RuntimeError, match=r"box_filter\(\): expected shift to be finite"):
        torchsat.box_filter(x, 1.0, shift=float("nan"))
    with pytest.raises(RuntimeError, match=r"box_filter\(\): expected radius_y to be finite and >= 0"):
        torchsat.box_filter(x, -1.0, shift=0.5)
    with pytest.raises(RuntimeError, match=r"box_filter\(\): expected shift as a number, a tensor or a pair"):
        torchsat.box_filter(x, 1.0, shift=(1.0, 2.0, 3.0))


# ----------------------------------------------------------------------------- integer images


@pytest.mark.parametrize("dtype", [torch.uint8, torch.int8, torch.int16, torch.int32, torch.int64, torch.bool])
def test_integer_images(dtype: torch.dtype, gen: torch.Generator) -> None:
    hi = 2 if dtype == torch.bool else 100
    x = torch.randint(0, hi, (2, 3, 7, 6), generator=gen).to(dtype)
    r = torch.rand(1, 1, 7, 6, generator=gen, dtype=torch.float64) * 4
    out = torchsat.box_filter(x, r, border="reflect")
    assert out.dtype == torch.float32
    ref = torchsat.box_filter(x.double(), r, border="reflect")
    torch.testing.assert_close(out, ref.float(), rtol=0, atol=0)
    out64 = torchsat.box_filter(x, r, border="reflect", dtype=torch.float64)
    assert out64.dtype == torch.float64 and torch.equal(out64, ref)
    # sums of integer boxes: the exact integers up to one float64 rounding (the mean times the area)
    sums = torchsat.box_filter(x, 1.5, border="zeros", normalized=False, dtype=torch.float64)
    exact = torchsat.box_filter(x.double(), 1.5, border="zeros").mul(9).round()
    assert float(((sums - exact).abs() / exact.clamp(min=1)).max()) <= 4e-16


def test_integer_sums_exact_beyond_float32() -> None:
    x = torch.full((1, 1, 64, 64), 2**31 - 1, dtype=torch.int64)
    out = torchsat.box_filter(x, 2.5, border="replicate", normalized=False, dtype=torch.float64)
    torch.testing.assert_close(out, torch.full_like(out, 25.0 * (2**31 - 1)), rtol=4e-16, atol=0)


def test_dtype_errors() -> None:
    with pytest.raises(TypeError, match=r"dtype=torch.float64 is for integer input"):
        torchsat.box_filter(torch.rand(3, 3), 1.0, dtype=torch.float64)
    with pytest.raises(TypeError, match=r"expected dtype to be None or a floating dtype"):
        torchsat.box_filter(torch.ones(3, 3, dtype=torch.uint8), 1.0, dtype=torch.int32)


def test_offset_deprecated_alias() -> None:
    x = torch.rand(1, 1, 5, 5)
    with pytest.warns(FutureWarning, match="offset= is deprecated, use value_offset="):
        old = torchsat.box_filter(x, 1.5, offset="mean")
    assert torch.equal(old, torchsat.box_filter(x, 1.5, value_offset="mean"))
    with pytest.raises(TypeError, match="both value_offset and its deprecated name offset"):
        torchsat.box_filter(x, 1.5, offset=0.5, value_offset=0.5)


def test_numpy_even_sizes() -> None:
    """Kornia's even kernel on a tiny image, by hand: [a, b, c] with k = 2 -> (a+b)/2, (b+c)/2, edge."""
    x = torch.tensor([[1.0, 2.0, 4.0]], dtype=torch.float64)
    out = torchsat.box_filter(x, (0.5, 1.0), shift=(0.0, 0.5), border="reflect")
    assert np.allclose(out.numpy(), [[1.5, 3.0, 3.0]])
