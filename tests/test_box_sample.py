"""Tests for ``torchsat.box_sample`` (box means at arbitrary centres) against float64 brute force."""

from __future__ import annotations

import pytest
import scipy.ndimage as ndi
import torch
import torch.nn.functional as F
from _util import (
    assert_box_sample_compiles,
    assert_box_sample_deterministic,
    assert_box_sample_table_twice_differentiable,
    capture_calls,
    opcheck_box_sample_backward,
    opcheck_samples,
)
from reference import BORDERS, box_sample_ref
from torch.autograd import gradcheck

import torchsat

ERRORS = (RuntimeError, ValueError, TypeError)


def away_from_integers(shape: tuple[int, ...], gen: torch.Generator, lo: int, hi: int) -> torch.Tensor:
    """float64 values k + u with integer k in [lo, hi) and u in [0.1, 0.9]."""
    k = torch.randint(lo, hi, shape, generator=gen).double()
    return k + 0.1 + 0.8 * torch.rand(shape, generator=gen, dtype=torch.float64)


def random_boxes(
    n: int, ho: int, wo: int, h: int, w: int, gen: torch.Generator, spread: float = 1.5
) -> tuple[torch.Tensor, torch.Tensor]:
    """Random (grid, half_size) in normalised units whose box edges stay >= 0.1 px from integers.

    Edges range over about ``spread`` times the image on each side, so boxes may be partly or
    wholly outside and larger than the image.
    """
    shape = (n, ho, wo)
    out_c, out_r = [], []
    for size in (w, h):
        a = away_from_integers(shape, gen, -int(spread * size), int(spread * size) + 1)
        b = away_from_integers(shape, gen, -int(spread * size), int(spread * size) + 1)
        lo, hi = torch.minimum(a, b), torch.maximum(a, b)
        hi = torch.where(hi - lo < 0.05, hi + 1.0, hi)  # keep the two edges apart
        out_c.append((lo + hi) / size - 1.0)
        out_r.append((hi - lo) / size)
    return torch.stack(out_c, -1), torch.stack(out_r, -1)


def pixel_grid(cx: torch.Tensor, cy: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """Normalised grid (..., 2) from pixel coordinates (x = column, y = row)."""
    return torch.stack([2 * cx / w - 1, 2 * cy / h - 1], -1)


# ----------------------------------------------------------------------------- values


@pytest.mark.parametrize("border", BORDERS)
def test_random_boxes_vs_reference(border: str, gen: torch.Generator) -> None:
    x = torch.rand(2, 3, 7, 9, generator=gen, dtype=torch.float64)
    grid, half = random_boxes(2, 5, 4, 7, 9, gen)
    out = torchsat.box_sample(torchsat.sat(x), grid, half, border=border)
    assert out.shape == (2, 3, 5, 4) and out.dtype == torch.float64
    torch.testing.assert_close(out, box_sample_ref(x, grid, half, border), rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("border", BORDERS)
def test_unrestricted_random_boxes(border: str, gen: torch.Generator) -> None:
    # Edges anywhere (integers included), centres inside and outside, tiny to huge boxes.
    x = torch.rand(1, 2, 6, 5, generator=gen, dtype=torch.float64)
    grid = torch.rand(1, 6, 7, 2, generator=gen, dtype=torch.float64) * 3.0 - 1.5
    # At least 0.05 px: the table lookup's cancellation error grows like 1/area.
    half = 0.02 + torch.rand(1, 6, 7, 2, generator=gen, dtype=torch.float64) ** 3 * 4.0
    grid[0, 0, :, :] = torch.tensor([[-1.0, -1.0], [0.0, 0.0], [1.0, 1.0], [-0.6, 0.2], [0.2, 0.6], [1, 0], [0, 1]])
    half[0, 0, :, :] = torch.tensor([[0.2, 0.4]])  # edges on integer pixel boundaries
    out = torchsat.box_sample(torchsat.sat(x), grid, half, border=border)
    torch.testing.assert_close(out, box_sample_ref(x, grid, half, border), rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("border", BORDERS)
def test_pixel_boxes_reproduce_image(border: str, gen: torch.Generator) -> None:
    h, w = 5, 8
    x = torch.rand(1, 2, h, w, generator=gen, dtype=torch.float64)
    ii, jj = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij")
    grid = pixel_grid(jj + 0.5, ii + 0.5, h, w)[None]
    half = torch.tensor([1.0 / w, 1.0 / h], dtype=torch.float64)  # half a pixel
    out = torchsat.box_sample(torchsat.sat(x), grid, half, border=border)
    torch.testing.assert_close(out, x, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize(
    "border, mode",
    [
        ("zeros", "constant"),
        ("replicate", "nearest"),
        ("reflect", "mirror"),
        ("symmetric", "reflect"),
        ("circular", "wrap"),
    ],
)
def test_integer_boxes_vs_scipy(border: str, mode: str, gen: torch.Generator) -> None:
    h, w = 9, 12
    x = torch.rand(1, 2, h, w, generator=gen, dtype=torch.float64)
    ii, jj = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij")
    grid = pixel_grid(jj + 0.5, ii + 0.5, h, w)[None]
    table = torchsat.sat(x)
    for ky, kx in [(0, 0), (1, 2), (3, 3), (10, 14)]:  # the last: larger than the image
        half = torch.tensor([(2 * kx + 1) / w, (2 * ky + 1) / h], dtype=torch.float64)
        out = torchsat.box_sample(table, grid, half, border=border)
        ref = ndi.uniform_filter(x.numpy(), (1, 1, 2 * ky + 1, 2 * kx + 1), mode=mode, cval=0.0)
        torch.testing.assert_close(out, torch.from_numpy(ref), rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("border", BORDERS)
def test_box_outside_the_image(border: str, gen: torch.Generator) -> None:
    x = torch.rand(1, 2, 4, 6, generator=gen, dtype=torch.float64)
    grid = torch.tensor([[[[3.0, 0.0], [0.0, -2.5], [-4.2, 3.3]]]], dtype=torch.float64)
    half = torch.tensor([0.3, 0.2], dtype=torch.float64)
    out = torchsat.box_sample(torchsat.sat(x), grid, half, border=border)
    ref = box_sample_ref(x, grid, half, border)
    torch.testing.assert_close(out, ref, rtol=1e-10, atol=1e-10)
    if border in ("zeros", "normalize"):
        assert torch.count_nonzero(out) == 0  # a box not meeting the image gives 0
    else:
        assert torch.count_nonzero(out) == out.numel()


def test_matches_avg_pool2d(gen: torch.Generator) -> None:
    x = torch.rand(2, 3, 12, 18, generator=gen, dtype=torch.float64)
    k = 3
    ci = torch.arange(12 // k, dtype=torch.float64) * k + k / 2
    cj = torch.arange(18 // k, dtype=torch.float64) * k + k / 2
    ii, jj = torch.meshgrid(ci, cj, indexing="ij")
    grid = pixel_grid(jj, ii, 12, 18)[None].expand(2, -1, -1, -1)
    half = torch.tensor([k / 18, k / 12], dtype=torch.float64)
    out = torchsat.box_sample(torchsat.sat(x), grid, half)
    torch.testing.assert_close(out, F.avg_pool2d(x, k), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("border", ["reflect", "symmetric", "wrap", "replicate", "normalize", "zero"])
def test_boxes_larger_than_image(border: str, gen: torch.Generator) -> None:
    x = torch.rand(1, 2, 3, 4, generator=gen, dtype=torch.float64)
    grid = torch.rand(1, 4, 4, 2, generator=gen, dtype=torch.float64) * 4 - 2
    half = 2.0 + torch.rand(1, 4, 4, 2, generator=gen, dtype=torch.float64) * 6  # 2x to 8x the image
    out = torchsat.box_sample(torchsat.sat(x), grid, half, border=border)
    torch.testing.assert_close(out, box_sample_ref(x, grid, half, border), rtol=1e-10, atol=1e-10)
    # A box of whole symmetric periods (2W x 2H, or 4W here) is the image mean, for wrap too.
    if border in ("wrap", "symmetric"):
        grid = torch.rand(1, 3, 3, 2, generator=gen, dtype=torch.float64) * 2 - 1
        out = torchsat.box_sample(torchsat.sat(x), grid, torch.tensor([4.0, 2.0], dtype=torch.float64), border=border)
        torch.testing.assert_close(out, x.mean((-2, -1), keepdim=True).expand_as(out), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize(
    "half_shape",
    [(), (2,), (1, 1, 1, 2), (2, 1, 1, 2), (2, 3, 4, 2), (2, 3, 4, 1), (1, 4, 1), (3, 4, 2)],
    ids=str,
)
def test_half_size_broadcasting(half_shape: tuple[int, ...], gen: torch.Generator) -> None:
    x = torch.rand(2, 2, 6, 7, generator=gen, dtype=torch.float64)
    grid = torch.rand(2, 3, 4, 2, generator=gen, dtype=torch.float64) * 2 - 1
    half = torch.rand(half_shape, generator=gen, dtype=torch.float64) * 0.7
    out = torchsat.box_sample(torchsat.sat(x), grid, half)
    ref = box_sample_ref(x, grid, half.expand(2, 3, 4, 2), "zero")
    torch.testing.assert_close(out, ref, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("border", ["zero", "reflect"])
def test_float32_table(border: str, gen: torch.Generator) -> None:
    x = torch.rand(2, 3, 16, 20, generator=gen)
    grid, half = random_boxes(2, 6, 5, 16, 20, gen, spread=0.8)
    half = half + 0.1  # boxes of at least a few pixels, so float32 table rounding stays small
    out = torchsat.box_sample(torchsat.sat(x), grid.float(), half.float(), border=border)
    assert out.dtype == torch.float32
    ref = box_sample_ref(x, grid.float(), half.float(), border)
    torch.testing.assert_close(out.double(), ref, rtol=0, atol=2e-5)


@pytest.mark.parametrize("shape", [(1, 1, 1, 1), (1, 1, 1, 9), (1, 1, 9, 1), (3, 1, 4, 4)], ids=str)
def test_small_images(shape: tuple[int, ...], gen: torch.Generator) -> None:
    x = torch.rand(shape, generator=gen, dtype=torch.float64)
    n, _, h, w = shape
    for border in BORDERS:
        grid, half = random_boxes(n, 3, 2, h, w, gen)
        out = torchsat.box_sample(torchsat.sat(x), grid, half, border=border)
        torch.testing.assert_close(out, box_sample_ref(x, grid, half, border), rtol=1e-10, atol=1e-10)


def test_large_table(gen: torch.Generator) -> None:
    x = torch.rand(1, 1, 1000, 1000, generator=gen, dtype=torch.float64)
    table = torchsat.sat(x)
    grid, half = random_boxes(1, 8, 8, 1000, 1000, gen, spread=0.5)
    out = torchsat.box_sample(table, grid, half, border="normalize")
    torch.testing.assert_close(out, box_sample_ref(x, grid, half, "normalize"), rtol=1e-9, atol=1e-9)


def test_empty_grid(gen: torch.Generator) -> None:
    table = torchsat.sat(torch.rand(2, 3, 4, 5, generator=gen))
    out = torchsat.box_sample(table, torch.zeros(2, 0, 7, 2), torch.tensor([0.1, 0.1]))
    assert out.shape == (2, 3, 0, 7)
    out = torchsat.box_sample(torchsat.sat(torch.rand(0, 3, 4, 5)), torch.zeros(0, 2, 2, 2), torch.tensor(0.1))
    assert out.shape == (0, 3, 2, 2)


def test_strides_and_layouts(gen: torch.Generator) -> None:
    x = torch.rand(2, 3, 9, 11, generator=gen, dtype=torch.float64)
    grid, half = random_boxes(2, 4, 5, 9, 11, gen)
    ref = torchsat.box_sample(torchsat.sat(x), grid, half, border="reflect")
    table = torchsat.sat(x)
    variants = {
        "channels_last_table": (table.contiguous(memory_format=torch.channels_last), grid, half),
        "transposed_table": (torchsat.sat(x.transpose(-1, -2).contiguous()).transpose(-1, -2), grid, half),
        "noncontig_grid": (table, grid.permute(3, 0, 1, 2).contiguous().permute(1, 2, 3, 0), half),
        "sliced_grid": (table, torch.stack([grid, -grid], 3).flatten(2, 3)[:, :, ::2], half),
        "expanded_half": (table, grid, half[:, :1, :1].expand_as(half)),
        "sliced_table": (torch.stack([table, -table], 2).flatten(1, 2)[:, ::2], grid, half),
    }
    for name, (t, g, hs) in variants.items():
        out = torchsat.box_sample(t, g, hs, border="reflect")
        expect = ref if name != "expanded_half" else torchsat.box_sample(table, g, hs.contiguous(), border="reflect")
        torch.testing.assert_close(out, expect, rtol=0, atol=1e-13, msg=name)


# ----------------------------------------------------------------------------- r -> 0


@pytest.mark.parametrize("border", BORDERS)
def test_half_size_zero(border: str, gen: torch.Generator) -> None:
    h, w = 5, 6
    x = torch.rand(1, 2, h, w, generator=gen, dtype=torch.float64)
    cx = away_from_integers((1, 3, 4), gen, 0, w)
    cy = away_from_integers((1, 3, 4), gen, 0, h)
    grid = pixel_grid(cx, cy, h, w)
    expect = x[0][:, cy.floor().long()[0], cx.floor().long()[0]][None]
    table = torchsat.sat(x)
    out = torchsat.box_sample(table, grid, torch.zeros(2, dtype=torch.float64), border=border)
    torch.testing.assert_close(out, expect, rtol=0, atol=1e-12)
    out = torchsat.box_sample(table, grid, torch.full((2,), 1e-5, dtype=torch.float64), border=border)
    torch.testing.assert_close(out, expect, rtol=0, atol=1e-6)
    # Zero on one axis only: a 1-D box along the other.
    half = torch.tensor([0.0, 0.3], dtype=torch.float64)
    out = torchsat.box_sample(table, grid, half, border=border)
    torch.testing.assert_close(out, box_sample_ref(x, grid, half, border), rtol=1e-10, atol=1e-10)


def test_half_size_zero_gradients(gen: torch.Generator) -> None:
    h, w = 4, 5
    x = torch.rand(1, 1, h, w, generator=gen, dtype=torch.float64)
    table = torchsat.sat(x).requires_grad_()
    grid = pixel_grid(away_from_integers((1, 2, 3), gen, 0, w), away_from_integers((1, 2, 3), gen, 0, h), h, w)
    grid.requires_grad_()
    half = torch.zeros(1, 2, 3, 2, dtype=torch.float64, requires_grad=True)
    gt, gg, gh = torch.autograd.grad(torchsat.box_sample(table, grid, half).sum(), (table, grid, half))
    assert torch.count_nonzero(gg) == 0
    assert torch.count_nonzero(gh) == 0
    # The table gradient is that of reading the containing pixel: the image gradient is a count.
    counts = torch.zeros(h, w, dtype=torch.float64)
    px = ((grid.detach()[..., 0] + 1) * w / 2).floor().long().flatten()
    py = ((grid.detach()[..., 1] + 1) * h / 2).floor().long().flatten()
    counts.index_put_((py, px), torch.ones(px.numel(), dtype=torch.float64), accumulate=True)
    image_grad = torch.ops.torchsat._sat_backward(gt)  # chain through sat's adjoint
    torch.testing.assert_close(image_grad[0, 0], counts, rtol=0, atol=1e-12)


# ----------------------------------------------------------------------------- gradients


@pytest.mark.parametrize("border", BORDERS)
def test_gradcheck(border: str, gen: torch.Generator) -> None:
    x = torch.rand(1, 2, 4, 5, generator=gen, dtype=torch.float64)
    table = torchsat.sat(x).requires_grad_()
    grid, half = random_boxes(1, 2, 3, 4, 5, gen)
    grid.requires_grad_()
    half.requires_grad_()
    fn = lambda t, g, hs: torchsat.box_sample(t, g, hs, border=border)  # noqa: E731
    assert gradcheck(fn, (table, grid, half))


def test_gradcheck_broadcast_half_size(gen: torch.Generator) -> None:
    x = torch.rand(2, 1, 4, 4, generator=gen, dtype=torch.float64)
    grid, half = random_boxes(2, 2, 2, 4, 4, gen, spread=0.3)
    half = half[:1, :1, :1].clone().requires_grad_()  # (1, 1, 1, 2), broadcast to every box
    grid.requires_grad_()
    assert gradcheck(lambda g, hs: torchsat.box_sample(torchsat.sat(x), g, hs, border="wrap"), (grid, half))


def test_gradcheck_through_sat(gen: torch.Generator) -> None:
    x = torch.rand(1, 1, 4, 5, generator=gen, dtype=torch.float64, requires_grad=True)
    grid, half = random_boxes(1, 3, 2, 4, 5, gen)
    assert gradcheck(lambda a: torchsat.box_sample(torchsat.sat(a), grid, half, border="normalize"), (x,))


@pytest.mark.parametrize("border", BORDERS)
def test_gradgradcheck_table(border: str, gen: torch.Generator) -> None:
    x = torch.rand(1, 2, 3, 4, generator=gen, dtype=torch.float64)
    grid, half = random_boxes(1, 2, 2, 3, 4, gen)
    assert_box_sample_table_twice_differentiable(x, grid, half, border)


@pytest.mark.usefixtures("restore_threads")
def test_determinism(gen: torch.Generator) -> None:
    x = torch.rand(2, 3, 64, 80, generator=gen)
    table = torchsat.sat(x).requires_grad_()
    grid = (torch.rand(2, 120, 90, 2, generator=gen) * 2.2 - 1.1).requires_grad_()
    half = (torch.rand(2, 120, 90, 2, generator=gen) * 0.5).requires_grad_()
    g = torch.rand(2, 3, 120, 90, generator=gen)
    assert_box_sample_deterministic(table, grid, half, g, "reflect")


# ----------------------------------------------------------------------------- op registration


def test_opcheck_box_sample(gen: torch.Generator) -> None:
    op = torch.ops.torchsat.box_sample.default
    x = torch.rand(2, 2, 4, 5, generator=gen, dtype=torch.float64)
    grid, half = random_boxes(2, 3, 2, 4, 5, gen)
    t = torchsat.sat(x)
    samples = [
        ((t.clone().requires_grad_(), grid, half), {"border": "zero"}),
        ((t, grid.clone().requires_grad_(), half), {"border": "normalize"}),
        ((t, grid, half.clone().requires_grad_()), {"border": "reflect"}),
        (
            (t.clone().requires_grad_(), grid.clone().requires_grad_(), half.clone().requires_grad_()),
            {"border": "wrap"},
        ),
        ((t, grid, half[:1, :1, :1].clone()), {"border": "replicate"}),
        ((t.float(), grid.float(), half.float().requires_grad_()), {}),
    ]
    opcheck_samples(op, samples)


def test_opcheck_box_sample_backward(gen: torch.Generator) -> None:
    op = torch.ops.torchsat._box_sample_backward.default
    x = torch.rand(1, 2, 4, 5, generator=gen, dtype=torch.float64)
    table = torchsat.sat(x).requires_grad_()
    grid, half = random_boxes(1, 3, 2, 4, 5, gen)
    grid.requires_grad_()
    half.requires_grad_()
    g = torch.rand(1, 2, 3, 2, generator=gen, dtype=torch.float64)
    for border, inputs in [("reflect", (table, grid, half)), ("normalize", (table,)), ("zero", (grid, half))]:
        t, gr, hs = (a if any(a is b for b in inputs) else a.detach() for a in (table, grid, half))
        out = torchsat.box_sample(t, gr, hs, border=border)
        calls = capture_calls(op, lambda out=out, inputs=inputs: torch.autograd.grad((out * g).sum(), inputs))
        assert calls, "box_sample's backward did not call torchsat::_box_sample_backward"
        for args, kwargs in calls:
            torch.library.opcheck(op, args, kwargs)
    opcheck_box_sample_backward(g, table, grid, half, "wrap")


def test_opcheck_box_sample_backward_table_path_requires_grad(gen: torch.Generator) -> None:
    # The table path is twice differentiable: opcheck with a differentiable grad argument.
    op = torch.ops.torchsat._box_sample_backward.default
    table = torchsat.sat(torch.rand(1, 2, 4, 5, generator=gen, dtype=torch.float64))
    grid, half = random_boxes(1, 3, 2, 4, 5, gen)
    g = torch.rand(1, 2, 3, 2, generator=gen, dtype=torch.float64, requires_grad=True)
    torch.library.opcheck(op, (g, table, grid, half, "zero", [True, False, False]))


def test_double_backward_through_grid_is_a_clear_error(gen: torch.Generator) -> None:
    table = torchsat.sat(torch.rand(1, 1, 4, 5, generator=gen, dtype=torch.float64)).requires_grad_()
    grid, half = random_boxes(1, 2, 2, 4, 5, gen)
    grid.requires_grad_()
    (gg,) = torch.autograd.grad(torchsat.box_sample(table, grid, half).sum(), grid, create_graph=True)
    with pytest.raises(NotImplementedError, match="grid"):
        torch.autograd.grad(gg.sum(), table)


def test_compile(gen: torch.Generator) -> None:
    x = torch.rand(2, 3, 8, 9, generator=gen, requires_grad=True)
    grid = (torch.rand(2, 4, 5, 2, generator=gen) * 2 - 1).requires_grad_()
    half = (torch.rand(2, 4, 5, 2, generator=gen) * 0.3 + 0.05).requires_grad_()
    assert_box_sample_compiles(x, grid, half, "wrap")


# ----------------------------------------------------------------------------- bad input


def _ok() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    return torch.zeros(2, 3, 5, 6), torch.zeros(2, 4, 4, 2), torch.full((2,), 0.1)


@pytest.mark.parametrize(
    "case, pattern",
    [
        ("table_3d", "table"),
        ("table_int", "table"),
        ("table_half", "table"),
        ("table_too_small", "table"),
        ("grid_3d", "grid"),
        ("grid_last_dim", "grid"),
        ("grid_batch", "grid batch"),
        ("grid_dtype", "dtype"),
        ("grid_device", "device.*meta"),
        ("half_last_dim", "half_size"),
        ("half_batch", "half_size"),
        ("half_negative", "half_size"),
        ("half_nan", "half_size"),
        ("half_device", "device.*meta"),
        ("table_device", "device.*meta"),
        ("border", "border"),
    ],
)
def test_bad_input(case: str, pattern: str) -> None:
    table, grid, half = _ok()
    torchsat.box_sample(table, grid, half)  # the unmodified case is fine
    border = "zero"
    if case == "table_3d":
        table = table[0]
    elif case == "table_int":
        table = table.long()
    elif case == "table_half":
        table = table.half()
    elif case == "table_too_small":
        table = torch.zeros(2, 3, 1, 6)
    elif case == "grid_3d":
        grid = grid[0]
    elif case == "grid_last_dim":
        grid = torch.zeros(2, 4, 4, 3)
    elif case == "grid_batch":
        grid = torch.zeros(3, 4, 4, 2)
    elif case == "grid_dtype":
        grid = grid.double()
    elif case == "grid_device":
        grid = grid.to("meta")
    elif case == "half_last_dim":
        half = torch.full((3,), 0.1)
    elif case == "half_batch":
        half = torch.full((3, 1, 1, 2), 0.1)
    elif case == "half_negative":
        half = torch.tensor([0.1, -0.1])
    elif case == "half_nan":
        half = torch.tensor([0.1, float("nan")])
    elif case == "half_device":
        half = half.to("meta")
    elif case == "table_device":
        table = table.to("meta")
    elif case == "border":
        border = "bogus"
    with pytest.raises(ERRORS, match=rf"(?i){pattern}"):
        torchsat.box_sample(table, grid, half, border=border)
