"""Border modes against the libraries people switch from: numpy.pad, F.pad, cv2, scipy, kornia.

Every mode is compared in float64 at 1e-12 with the peer's own name for it (the table in the
README), boxes wider than the image included where the peer allows them, gradients included.
"""

from __future__ import annotations

import cv2
import kornia
import numpy as np
import pytest
import scipy.ndimage as ndi
import torch
import torch.nn.functional as F
from reference import BORDERS, box_filter_ref

import torchsat
from torchsat.ops import BORDER_ALIASES

#: torchsat border -> the peer's name (None: the peer has no such mode)
NUMPY = {"zeros": "constant", "replicate": "edge", "reflect": "reflect", "symmetric": "symmetric", "circular": "wrap"}
TORCH = {"zeros": "constant", "replicate": "replicate", "reflect": "reflect", "circular": "circular"}
SCIPY = {"zeros": "constant", "replicate": "nearest", "reflect": "mirror", "symmetric": "reflect", "circular": "wrap"}
CV2 = {
    "zeros": cv2.BORDER_CONSTANT,
    "replicate": cv2.BORDER_REPLICATE,
    "reflect": cv2.BORDER_REFLECT_101,
    "symmetric": cv2.BORDER_REFLECT,
}
KORNIA = {"zeros": "constant", "replicate": "replicate", "reflect": "reflect", "circular": "circular"}


def numpy_box(x: np.ndarray, ky: int, kx: int, mode: str) -> np.ndarray:
    """ky x kx box mean of an (H, W) array centred on each pixel (odd sizes), via numpy.pad."""
    py, px = ky // 2, kx // 2
    e = np.pad(x, ((py, py), (px, px)), mode=mode)
    c = np.pad(e.cumsum(0).cumsum(1), ((1, 0), (1, 0)))
    h, w = x.shape
    s = c[ky : ky + h, kx : kx + w] - c[:h, kx : kx + w] - c[ky : ky + h, :w] + c[:h, :w]
    return s / (ky * kx)


@pytest.mark.parametrize("border", list(NUMPY))
@pytest.mark.parametrize("size", [(1, 1), (3, 5), (7, 3), (11, 9), (25, 31)], ids=str)
@pytest.mark.parametrize("shape", [(1, 1), (1, 6), (5, 1), (4, 7)], ids=str)
def test_numpy_pad(border: str, size: tuple[int, int], shape: tuple[int, int], gen: torch.Generator) -> None:
    """numpy.pad extends by any width, so boxes many times wider than the image are compared too."""
    x = torch.rand(shape, generator=gen, dtype=torch.float64)
    ky, kx = size
    out = torchsat.box_filter(x, (ky / 2, kx / 2), border=border)
    ref = numpy_box(x.numpy(), ky, kx, NUMPY[border])
    torch.testing.assert_close(out, torch.from_numpy(ref), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("border", list(TORCH))
@pytest.mark.parametrize("k", [1, 3, 5, 7])
def test_torch_pad_values_and_gradients(border: str, k: int, gen: torch.Generator) -> None:
    """F.pad + avg_pool2d, the way PyTorch code writes a box filter; image gradients agree too."""
    x = torch.rand(2, 3, 5, 8, generator=gen, dtype=torch.float64, requires_grad=True)
    g = torch.rand(2, 3, 5, 8, generator=gen, dtype=torch.float64)
    p = k // 2
    ref = F.avg_pool2d(F.pad(x, (p, p, p, p), mode=TORCH[border]), k, stride=1)
    (gref,) = torch.autograd.grad(ref, x, g)
    out = torchsat.box_filter(x, k / 2, border=border)
    (gout,) = torch.autograd.grad(out, x, g)
    torch.testing.assert_close(out, ref, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(gout, gref, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("border", list(SCIPY))
@pytest.mark.parametrize("size", [(1, 1), (3, 3), (5, 9), (13, 15)], ids=str)
def test_scipy_uniform_filter(border: str, size: tuple[int, int], gen: torch.Generator) -> None:
    x = torch.rand(6, 7, generator=gen, dtype=torch.float64)
    ref = ndi.uniform_filter(x.numpy(), size, mode=SCIPY[border], cval=0.0)
    out = torchsat.box_filter(x, (size[0] / 2, size[1] / 2), border=border)
    torch.testing.assert_close(out, torch.from_numpy(ref), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("border", list(CV2))
@pytest.mark.parametrize("size", [(1, 1), (3, 3), (5, 3), (9, 7)], ids=str)
def test_cv2_box_filter(border: str, size: tuple[int, int], gen: torch.Generator) -> None:
    x = torch.rand(8, 9, generator=gen, dtype=torch.float64)
    ky, kx = size
    ref = cv2.boxFilter(x.numpy(), cv2.CV_64F, (kx, ky), borderType=CV2[border])
    out = torchsat.box_filter(x, (ky / 2, kx / 2), border=border)
    torch.testing.assert_close(out, torch.from_numpy(ref), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("border", list(KORNIA))
@pytest.mark.parametrize("size", [(3, 3), (5, 3), (7, 5)], ids=str)
def test_kornia_box_blur(border: str, size: tuple[int, int], gen: torch.Generator) -> None:
    x = torch.rand(2, 3, 8, 9, generator=gen, dtype=torch.float64)
    ref = kornia.filters.box_blur(x, size, border_type=KORNIA[border])
    out = torchsat.box_filter(x, (size[0] / 2, size[1] / 2), border=border)
    torch.testing.assert_close(out, ref, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("border", ["reflect", "symmetric"])
def test_mirrors_differ_by_the_edge_pixel(border: str) -> None:
    """reflect (edge not repeated) and symmetric (edge repeated) on the smallest example."""
    x = torch.tensor([[1.0, 2.0, 3.0]], dtype=torch.float64)
    out = torchsat.box_filter(x, (0.5, 1.5), border=border)
    expected = {"reflect": [[5 / 3, 2.0, 7 / 3]], "symmetric": [[4 / 3, 2.0, 8 / 3]]}[border]
    torch.testing.assert_close(out, torch.tensor(expected, dtype=torch.float64), rtol=1e-15, atol=1e-15)


@pytest.mark.parametrize("alias", list(BORDER_ALIASES))
def test_aliases_mean_the_same(alias: str, gen: torch.Generator) -> None:
    x = torch.rand(1, 2, 5, 6, generator=gen, dtype=torch.float64)
    r = torch.rand(1, 1, 5, 6, generator=gen, dtype=torch.float64) * 4
    canonical = BORDER_ALIASES[alias]
    assert torch.equal(torchsat.box_filter(x, r, border=alias), torchsat.box_filter(x, r, border=canonical))
    grid = torch.rand(1, 3, 4, 2, generator=gen, dtype=torch.float64) * 3 - 1.5
    table = torchsat.sat(x)
    assert torch.equal(
        torchsat.box_sample(table, grid, 0.7, border=alias), torchsat.box_sample(table, grid, 0.7, border=canonical)
    )
    assert repr(torchsat.nn.BoxSample(border=alias)) == f"BoxSample(border='{canonical}')"


@pytest.mark.parametrize("local", [True, False], ids=["local", "table"])
@pytest.mark.parametrize("border", BORDERS)
def test_wide_fractional_boxes_with_gradients(border: str, local: bool, simd_level: str, gen: torch.Generator) -> None:
    """Per-pixel radii up to 3x the image, fractional: values against the reference, gradcheck."""
    from _util import local_tables

    x = torch.rand(1, 2, 3, 4, generator=gen, dtype=torch.float64)
    ry = (torch.rand(1, 1, 3, 4, generator=gen, dtype=torch.float64) * 9 + 0.05).requires_grad_()
    rx = (torch.rand(1, 2, 3, 4, generator=gen, dtype=torch.float64) * 12 + 0.05).requires_grad_()
    with local_tables(local):
        out = torchsat.box_filter(x, (ry, rx), border=border)
        torch.testing.assert_close(out, box_filter_ref(x, ry, rx, border), rtol=1e-11, atol=1e-11)
        xi = x.clone().requires_grad_()
        assert torch.autograd.gradcheck(lambda a, b, c: torchsat.box_filter(a, (b, c), border=border), (xi, ry, rx))
