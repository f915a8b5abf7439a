"""``torchsat.box_sample`` with per-channel grids ``(N, K, Ho, Wo, 2)``, ``K = C F``: output channel k
reads table channel ``k // F`` with its own boxes, against the float64 reference (tests/reference.py)."""

from __future__ import annotations

import pytest
import torch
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

ops = torch.ops.torchsat


def boxes(shape: tuple[int, ...], gen: torch.Generator, dtype: torch.dtype = torch.float64):
    """Centres inside, across and outside the image; half sizes from a tenth of a pixel to wider
    than the image (normalised units), of ``shape + (2,)``."""
    grid = (torch.rand(*shape, 2, generator=gen, dtype=dtype) * 2 - 1) * 1.4
    half = 0.05 + torch.rand(*shape, 2, generator=gen, dtype=dtype) ** 2 * 1.5
    return grid, half


def image(n: int, c: int, h: int, w: int, gen: torch.Generator) -> torch.Tensor:
    return torch.rand(n, c, h, w, generator=gen, dtype=torch.float64)


# ----------------------------------------------------------------------------- values


@pytest.mark.parametrize("border", BORDERS)
@pytest.mark.parametrize("f", [1, 3])
def test_vs_reference(border: str, f: int, gen: torch.Generator) -> None:
    x = image(2, 2, 7, 9, gen)
    grid, half = boxes((2, 2 * f, 4, 5), gen)
    out = torchsat.box_sample(torchsat.sat(x), grid, half, border=border)
    assert out.shape == (2, 2 * f, 4, 5) and out.dtype == torch.float64
    torch.testing.assert_close(out, box_sample_ref(x, grid, half, border), rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("border", ["zeros", "normalize", "circular"])
@pytest.mark.parametrize(
    "grid_batch, half_shape",
    [(2, (2, 6, 3, 4, 2)), (1, (1, 6, 3, 4, 2)), (1, (1, 6, 1, 1, 2)), (2, (6, 1, 1, 2)), (1, (2,)), (2, ())],
    ids=str,
)
def test_shared_grid_and_broadcast_half(border: str, grid_batch: int, half_shape, gen: torch.Generator) -> None:
    x = image(2, 3, 6, 8, gen)
    grid, _ = boxes((grid_batch, 6, 3, 4), gen)
    half = 0.05 + torch.rand(half_shape, generator=gen, dtype=torch.float64) * 0.8
    out = torchsat.box_sample(torchsat.sat(x), grid, half, border=border)
    torch.testing.assert_close(out, box_sample_ref(x, grid, half, border), rtol=1e-10, atol=1e-10)


def test_one_box_per_channel_is_the_shared_form_per_channel(gen: torch.Generator) -> None:
    # K = C: channel c through grid c is the (N, Ho, Wo, 2) form on channel c alone, bit for bit
    x = image(2, 3, 5, 6, gen)
    table = torchsat.sat(x)
    grid, half = boxes((2, 3, 4, 4), gen)
    out = torchsat.box_sample(table, grid, half, border="reflect")
    for c in range(3):
        one = torchsat.box_sample(table[:, c : c + 1], grid[:, c], half[:, c], border="reflect")
        assert torch.equal(out[:, c : c + 1], one)


def test_float32(gen: torch.Generator) -> None:
    x = image(1, 2, 16, 12, gen)
    grid, half = boxes((1, 4, 5, 5), gen)
    ref = box_sample_ref(x, grid, half, "zeros")
    out = torchsat.box_sample(torchsat.sat(x).float(), grid.float(), half.float())
    assert out.dtype == torch.float32
    # float32 table entries (up to 192 here) rounded by 2^-24 relative, over boxes of >= 0.3 px^2
    torch.testing.assert_close(out.double(), ref, rtol=0, atol=2e-3)
    # float32 grid with a float64 table: the coordinates' rounding only
    out = torchsat.box_sample(torchsat.sat(x), grid.float(), half.float())
    torch.testing.assert_close(out, box_sample_ref(x, grid.float(), half.float(), "zeros"), rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize(
    "shape, k, ho, wo",
    [((1, 1, 1, 1), 2, 3, 3), ((1, 2, 1, 7), 4, 1, 1), ((3, 1, 5, 1), 1, 2, 5), ((1, 2, 4, 4), 2, 0, 3)],
    ids=str,
)
def test_small_and_empty(shape, k: int, ho: int, wo: int, gen: torch.Generator) -> None:
    x = image(*shape, gen)
    grid, half = boxes((shape[0], k, ho, wo), gen)
    out = torchsat.box_sample(torchsat.sat(x), grid, half, border="symmetric")
    assert out.shape == (shape[0], k, ho, wo)
    torch.testing.assert_close(out, box_sample_ref(x, grid, half, "symmetric"), rtol=1e-10, atol=1e-10)


def test_no_channels_and_no_batch() -> None:
    grid = torch.zeros(2, 0, 3, 4, 2)
    assert torchsat.box_sample(torch.zeros(2, 0, 5, 5), grid, 0.1).shape == (2, 0, 3, 4)
    assert torchsat.box_sample(torch.zeros(0, 2, 5, 5), torch.zeros(1, 4, 3, 4, 2), 0.1).shape == (0, 4, 3, 4)
    t = torch.zeros(1, 2, 5, 5, requires_grad=True)
    g = torch.zeros(1, 4, 0, 4, 2, requires_grad=True)
    h = torch.full((2,), 0.1, requires_grad=True)
    out = torchsat.box_sample(t, g, h)
    assert out.shape == (1, 4, 0, 4)
    grads = torch.autograd.grad(out.sum(), (t, g, h))
    assert [a.shape for a in grads] == [t.shape, g.shape, h.shape] and all((a == 0).all() for a in grads)


def test_strides_and_layouts(gen: torch.Generator) -> None:
    x = image(2, 2, 6, 7, gen)
    table = torchsat.sat(x)
    grid, half = boxes((2, 4, 5, 3), gen)
    ref = torchsat.box_sample(table, grid, half, border="replicate")
    variants = [
        (table.contiguous(memory_format=torch.channels_last), grid, half),
        (table, grid.transpose(2, 3).contiguous().transpose(2, 3), half),  # Ho/Wo strides swapped
        (table, grid.flip(1).contiguous().flip(1), half),  # negative-stride-like view made dense
        (table, torch.stack((grid[..., 0], grid[..., 1]), 0).movedim(0, -1), half),  # component stride
        (table, grid, half.transpose(2, 3).contiguous().transpose(2, 3)),  # Ho, Wo not mergeable
        (table, grid, half[..., :1].expand(2, 4, 5, 3, 2) * torch.tensor([1.0, 1.0], dtype=torch.float64)),
    ]
    for t, g, h in variants[:5]:
        torch.testing.assert_close(torchsat.box_sample(t, g, h, border="replicate"), ref, rtol=0, atol=0)
    t, g, h = variants[5]
    torch.testing.assert_close(
        torchsat.box_sample(t, g, h, border="replicate"), box_sample_ref(x, g, h, "replicate"), rtol=1e-10, atol=1e-10
    )
    # expanded (stride-0) grid and half size: the values of their dense copies
    g1 = grid[:1].expand(2, 4, 5, 3, 2)
    h1 = half[:1, :, :1, :1].expand(2, 4, 5, 3, 2)
    torch.testing.assert_close(
        torchsat.box_sample(table, g1, h1), torchsat.box_sample(table, g1.contiguous(), h1.contiguous()), rtol=0, atol=0
    )


def test_levels_vs_reference(simd_level: str, gen: torch.Generator) -> None:
    x = image(2, 2, 9, 11, gen)
    grid, half = boxes((1, 6, 4, 5), gen)
    for border in BORDERS:
        out = torchsat.box_sample(torchsat.sat(x), grid, half, border=border)
        torch.testing.assert_close(out, box_sample_ref(x, grid, half, border), rtol=1e-10, atol=1e-10)


def test_levels_gradients_agree(simd_level: str, gen: torch.Generator) -> None:
    # the gradients at this level against float64 finite differences of the reference
    x = image(1, 2, 5, 6, gen)
    grid, half = boxes((1, 4, 2, 3), gen)
    table = torchsat.sat(x).requires_grad_()
    grid.requires_grad_()
    half.requires_grad_()
    assert gradcheck(lambda t, g, h: torchsat.box_sample(t, g, h, border="circular"), (table, grid, half))


# ----------------------------------------------------------------------------- gradients


@pytest.mark.parametrize("border", BORDERS)
def test_gradcheck(border: str, gen: torch.Generator) -> None:
    table = torchsat.sat(image(2, 2, 4, 5, gen)).requires_grad_()
    grid, half = boxes((2, 4, 2, 3), gen)
    grid.requires_grad_()
    half.requires_grad_()
    assert gradcheck(lambda t, g, h: torchsat.box_sample(t, g, h, border=border), (table, grid, half))


@pytest.mark.parametrize("half_shape", [(1, 4, 1, 1, 2), (3, 4, 2, 3, 2), (2,)], ids=str)
@pytest.mark.parametrize("border", ["zeros", "normalize"])
def test_gradcheck_shared_grid(half_shape, border: str, gen: torch.Generator) -> None:
    # a grid of batch size 1 and broadcast half sizes: gradients summed over the batch in the kernel
    table = torchsat.sat(image(3, 2, 4, 5, gen)).requires_grad_()
    grid, _ = boxes((1, 4, 2, 3), gen)
    half = (0.1 + torch.rand(half_shape, generator=gen, dtype=torch.float64)).requires_grad_()
    grid.requires_grad_()
    assert gradcheck(lambda t, g, h: torchsat.box_sample(t, g, h, border=border), (table, grid, half))


def test_gradcheck_shared_grid_shared_form(gen: torch.Generator) -> None:
    # the (N, Ho, Wo, 2) form with a grid of batch size 1
    table = torchsat.sat(image(3, 2, 4, 5, gen)).requires_grad_()
    grid, half = boxes((1, 2, 3), gen)
    grid.requires_grad_()
    half.requires_grad_()
    assert gradcheck(lambda t, g, h: torchsat.box_sample(t, g, h, border="reflect"), (table, grid, half))


@pytest.mark.parametrize("border", BORDERS)
def test_gradgradcheck_table(border: str, gen: torch.Generator) -> None:
    x = image(1, 2, 3, 4, gen)
    grid, half = boxes((1, 4, 2, 2), gen)
    assert_box_sample_table_twice_differentiable(x, grid, half, border)


@pytest.mark.usefixtures("restore_threads")
def test_determinism(gen: torch.Generator) -> None:
    table = torchsat.sat(torch.rand(3, 2, 40, 50, generator=gen)).requires_grad_()
    grid, half = boxes((1, 6, 30, 20), gen, torch.float32)
    grid.requires_grad_()
    half = half[:, :, :1, :1].clone().requires_grad_()
    g = torch.rand(3, 6, 30, 20, generator=gen)
    assert_box_sample_deterministic(table, grid, half, g, "symmetric")


# ----------------------------------------------------------------------------- registration


def test_opcheck(gen: torch.Generator) -> None:
    t = torchsat.sat(image(2, 2, 4, 5, gen))
    grid, half = boxes((2, 4, 3, 2), gen)
    samples = [
        ((t.clone().requires_grad_(), grid, half), {"border": "zeros"}),
        ((t, grid.clone().requires_grad_(), half), {"border": "normalize"}),
        ((t, grid[:1].clone().requires_grad_(), half[:1, :, :1, :1].clone().requires_grad_()), {"border": "reflect"}),
        ((t.clone().requires_grad_(), grid.clone().requires_grad_(), half.clone().requires_grad_()), {}),
        ((t.float(), grid.float(), half.float().requires_grad_()), {"border": "circular"}),
    ]
    opcheck_samples(ops.box_sample.default, samples)


def test_opcheck_backward(gen: torch.Generator) -> None:
    op = ops._box_sample_backward.default
    table = torchsat.sat(image(2, 2, 4, 5, gen)).requires_grad_()
    grid, half = boxes((1, 4, 3, 2), gen)
    grid.requires_grad_()
    half = half[:, :, :1].clone().requires_grad_()
    g = torch.rand(2, 4, 3, 2, generator=gen, dtype=torch.float64)
    out = torchsat.box_sample(table, grid, half, border="symmetric")
    calls = capture_calls(op, lambda: torch.autograd.grad((out * g).sum(), (table, grid, half)))
    assert calls
    for args, kwargs in calls:
        torch.library.opcheck(op, args, kwargs)
    opcheck_box_sample_backward(g, table, grid, half, "zeros")
    gr = g.clone().requires_grad_()  # the table path is twice differentiable
    torch.library.opcheck(op, (gr, table.detach(), grid.detach(), half.detach(), "zeros", [True, False, False]))


def test_compile(gen: torch.Generator) -> None:
    x = torch.rand(2, 3, 8, 9, generator=gen, requires_grad=True)
    grid = (torch.rand(1, 6, 4, 5, 2, generator=gen) * 2 - 1).requires_grad_()
    half = (torch.rand(1, 6, 1, 1, 2, generator=gen) * 0.3 + 0.05).requires_grad_()
    assert_box_sample_compiles(x, grid, half, "symmetric")


@pytest.mark.parametrize("border", ["zeros", "reflect", "replicate"])
@pytest.mark.parametrize("grid_batch, half_shape", [(2, (2, 4, 3, 5, 2)), (1, (1, 4, 1, 1, 2)), (1, (2,))], ids=str)
def test_generic_twin_matches_cpu(border: str, grid_batch: int, half_shape, gen: torch.Generator) -> None:
    table = torchsat.sat(image(2, 2, 6, 7, gen))
    grid, _ = boxes((grid_batch, 4, 3, 5), gen)
    half = torch.rand(half_shape, generator=gen, dtype=torch.float64) * 0.6
    half.view(-1)[0] = 0.0  # a box of size 0 on one axis
    ref = ops.box_sample(table, grid, half, border)
    torch.testing.assert_close(ops._box_sample_generic(table, grid, half, border), ref, rtol=1e-12, atol=1e-12)
    g = torch.randn(ref.shape, generator=gen, dtype=torch.float64)
    for mask in ([True, True, True], [True, False, False], [False, True, False], [False, False, True]):
        got = ops._box_sample_backward_generic(g, table, grid, half, border, mask)
        exp = ops._box_sample_backward(g, table, grid, half, border, mask)
        for a, b in zip(got, exp):
            assert a.shape == b.shape
            # gradients grow like 1 / box size: compare relative to the largest
            scale = max(1.0, b.abs().max().item()) if b.numel() else 1.0
            torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10 * scale)


# ----------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    "grid_shape, half_shape, pattern",
    [
        ((2, 5, 3, 4, 2), (2,), r"expected per-channel grid \(N, K, Ho, Wo, 2\) with K a multiple of the table's "
         r"C = 2 \(K / C boxes per channel\), but got K = 5"),
        ((3, 4, 3, 4, 2), (2,), r"expected grid batch size 2 \(the batch size of table\) or 1, but got 3"),
        ((2, 4, 3, 4, 2), (2, 3, 3, 4, 2), r"expected half_size broadcastable to \(N, K, Ho, Wo, 2\) = "
         r"\[2, 4, 3, 4, 2\], but got shape \[2, 3, 3, 4, 2\]"),
        ((2, 4, 3, 4, 3), (2,), r"expected grid of shape \(N, Ho, Wo, 2\) or \(N, K, Ho, Wo, 2\)"),
        ((2, 1, 4, 3, 4, 2), (2,), r"expected grid of shape \(N, Ho, Wo, 2\) or \(N, K, Ho, Wo, 2\)"),
    ],
    ids=["K", "batch", "half", "last", "6d"],
)
def test_bad_shapes(grid_shape, half_shape, pattern: str) -> None:
    table = torch.zeros(2, 2, 6, 7)
    for fn in (torchsat.box_sample, ops.box_sample, ops._box_sample_generic):
        with pytest.raises(RuntimeError, match=r"box_sample\(\): " + pattern):
            fn(table, torch.zeros(grid_shape), torch.full(half_shape, 0.1))
    with pytest.raises(RuntimeError, match=pattern):  # the fake kernel words it the same
        meta = {"device": "meta"}
        ops.box_sample(table.to("meta"), torch.zeros(grid_shape, **meta), torch.full(half_shape, 0.1, **meta))


def test_bad_grad_shape() -> None:
    table, grid, half = torch.zeros(2, 2, 6, 7), torch.zeros(2, 4, 3, 4, 2), torch.full((2,), 0.1)
    pattern = r"_box_sample_backward\(\): expected grad of shape \(N, K, Ho, Wo\) = \(2, 4, 3, 4\), but got shape"
    for op in (ops._box_sample_backward, ops._box_sample_backward_generic):
        with pytest.raises(RuntimeError, match=pattern):
            op(torch.zeros(2, 2, 3, 4), table, grid, half, "zeros", [True, True, True])
