"""torchsat.nn.box_conv2d / BoxConv2d against an explicit-kernel transcription of box-convolutions'
reference forward (Burkov and Lempitsky 2018), and gradcheck."""

from __future__ import annotations

import math

import pytest
import torch

import torchsat._box_conv
from torchsat.nn import BoxConv2d, box_conv2d


def overlap(a0: float, a1: float, b0: float, b1: float) -> float:
    return max(0.0, min(a1, b1) - max(a0, b0))


def explicit_kernel(x_min: float, x_max: float, y_min: float, y_max: float) -> torch.Tensor:
    """The box as a dense kernel: cell (k, l) weighs |[k, k+1] ∩ [x_min, x_max+1]| |[l, l+1] ∩ ...|."""
    kh = math.ceil(max(abs(x_min), abs(x_max + 1))) + 1
    kw = math.ceil(max(abs(y_min), abs(y_max + 1))) + 1
    rows = torch.tensor([overlap(k, k + 1, x_min, x_max + 1) for k in range(-kh, kh + 1)], dtype=torch.float64)
    cols = torch.tensor([overlap(k, k + 1, y_min, y_max + 1) for k in range(-kw, kw + 1)], dtype=torch.float64)
    return rows[:, None] * cols[None, :]


def box_conv_ref(x: torch.Tensor, x_min, x_max, y_min, y_max, normalized: bool) -> torch.Tensor:
    """Correlate each channel with each of its explicit box kernels (zero padding)."""
    n, c, h, w = x.shape
    nf = x_min.shape[1]
    out = torch.empty(n, c * nf, h, w, dtype=torch.float64)
    for ci in range(c):
        for f in range(nf):
            p = [float(t[ci, f].detach()) for t in (x_min, x_max, y_min, y_max)]
            k = explicit_kernel(*p)
            ph, pw = k.shape[0] // 2, k.shape[1] // 2
            o = torch.nn.functional.conv2d(x[:, ci : ci + 1].double(), k[None, None], padding=(ph, pw))
            if normalized:
                o = o / ((p[1] - p[0] + 1) * (p[3] - p[2] + 1))
            out[:, ci * nf + f] = o[:, 0]
    return out


def random_boxes(c: int, nf: int, h: int, w: int, gen: torch.Generator) -> list[torch.Tensor]:
    def edges(n: int) -> tuple[torch.Tensor, torch.Tensor]:
        lo = (torch.rand(c, nf, generator=gen, dtype=torch.float64) - 0.5) * 2 * n
        size = torch.rand(c, nf, generator=gen, dtype=torch.float64) * n + 0.2
        return lo, lo + size - 1

    return [*edges(h), *edges(w)]


@pytest.mark.parametrize("normalized", [True, False])
@pytest.mark.parametrize("shape", [(2, 3, 7, 9), (1, 1, 1, 5), (1, 2, 6, 1)], ids=str)
def test_against_explicit_kernels(normalized: bool, shape: tuple[int, ...], gen: torch.Generator) -> None:
    x = torch.rand(shape, generator=gen, dtype=torch.float64)
    params = random_boxes(shape[1], 4, shape[2], shape[3], gen)
    out = box_conv2d(x, *params, normalized=normalized)
    assert out.shape == (shape[0], shape[1] * 4, shape[2], shape[3])
    torch.testing.assert_close(out, box_conv_ref(x, *params, normalized), rtol=1e-12, atol=1e-12)


def test_float32_and_integer_edges(gen: torch.Generator) -> None:
    x = torch.rand(1, 2, 8, 8, generator=gen)
    params = [torch.tensor([[-2.0, 0.0], [1.0, -3.0]]), torch.tensor([[2.0, 3.0], [1.0, 0.0]])] * 2
    out = box_conv2d(x, *params)
    assert out.dtype == torch.float32
    torch.testing.assert_close(out.double(), box_conv_ref(x, *params, True), rtol=1e-6, atol=1e-6)


def test_gradcheck(gen: torch.Generator) -> None:
    x = torch.rand(1, 2, 5, 6, generator=gen, dtype=torch.float64, requires_grad=True)
    params = [p.requires_grad_() for p in random_boxes(2, 2, 5, 6, gen)]
    assert torch.autograd.gradcheck(lambda *a: box_conv2d(*a, normalized=True), (x, *params))
    assert torch.autograd.gradcheck(lambda *a: box_conv2d(*a, normalized=False), (x, *params))


@pytest.mark.parametrize("chunk", [1, 2, 5])
def test_chunks_and_gradients_vs_reference(chunk: int, monkeypatch: pytest.MonkeyPatch, gen: torch.Generator) -> None:
    # every chunking of the input channels: values, the image gradient against autograd through the
    # explicit kernels, and the edge gradients against central differences of them
    # of the box_sample composition (the route off the CPU; the CPU's fused kernel: test_box_conv_fused)
    monkeypatch.setattr(torchsat._box_conv, "_BOX_CONV_CHUNK", chunk)
    x = torch.rand(2, 3, 6, 7, generator=gen, dtype=torch.float64, requires_grad=True)
    params = [p.requires_grad_() for p in random_boxes(3, 2, 6, 7, gen)]
    for normalized in (True, False):
        out = torchsat._box_conv._BoxConv.apply(x, torch.stack(params, -1), normalized)
        ref = box_conv_ref(x, *params, normalized)
        torch.testing.assert_close(out, ref, rtol=1e-12, atol=1e-12)
        g = torch.rand(out.shape, generator=gen, dtype=torch.float64)
        got = torch.autograd.grad((out * g).sum(), (x, *params))
        (gx,) = torch.autograd.grad((ref * g).sum(), x)
        torch.testing.assert_close(got[0], gx, rtol=1e-12, atol=1e-12)
        eps = 1e-6
        for p, gp in zip(params, got[1:]):
            fd = torch.zeros_like(p)
            for i in range(p.numel()):
                e = torch.zeros_like(p).view(-1)
                e[i] = eps
                e = e.view_as(p)
                with torch.no_grad():
                    p += e
                    hi = (box_conv_ref(x, *params, normalized) * g).sum()
                    p -= 2 * e
                    lo = (box_conv_ref(x, *params, normalized) * g).sum()
                    p += e
                fd.view(-1)[i] = (hi - lo) / (2 * eps)
            torch.testing.assert_close(gp, fd, rtol=1e-6, atol=1e-6)


def test_box_of_size_zero(gen: torch.Generator) -> None:
    # x_max = x_min - 1: a box of height 0; its sum is 0, its mean the limit (the pixel row under it)
    x = torch.rand(1, 1, 5, 5, generator=gen, dtype=torch.float64)
    lo = torch.tensor([[0.5]], dtype=torch.float64)
    y0, y1 = torch.tensor([[0.0]], dtype=torch.float64), torch.tensor([[0.0]], dtype=torch.float64)
    summed = box_conv2d(x, lo, lo - 1, y0, y1, normalized=False)
    assert torch.equal(summed, torch.zeros_like(summed))
    mean = box_conv2d(x, lo, lo - 1, y0, y1)
    torch.testing.assert_close(mean[0, 0, :-1], x[0, 0, :-1], rtol=0, atol=1e-12)  # row i + 0.5: pixel row i
    assert torch.isfinite(mean).all()


def test_empty(gen: torch.Generator) -> None:
    x = torch.rand(0, 2, 4, 4, requires_grad=True)
    params = [p.float().requires_grad_() for p in random_boxes(2, 3, 4, 4, gen)]
    out = box_conv2d(x, *params)
    assert out.shape == (0, 6, 4, 4)
    grads = torch.autograd.grad(out.sum(), (x, *params))
    assert all((g == 0).all() for g in grads)


def test_compile(gen: torch.Generator) -> None:
    torch._dynamo.reset()
    x = torch.rand(2, 3, 8, 9, generator=gen, requires_grad=True)
    params = [p.float().requires_grad_() for p in random_boxes(3, 2, 8, 9, gen)]
    f = lambda *a: box_conv2d(*a, normalized=False)  # noqa: E731
    # aot_eager: capture, fake kernels and AOT autograd; Inductor runs every op in test_nn/test_func
    cf = torch.compile(f, fullgraph=True, backend="aot_eager")
    out, ref = cf(x, *params), f(x, *params)
    torch.testing.assert_close(out, ref)
    g = torch.rand(out.shape, generator=gen)
    leaves = (x, *params)
    for a, b in zip(torch.autograd.grad((out * g).sum(), leaves), torch.autograd.grad((ref * g).sum(), leaves)):
        torch.testing.assert_close(a, b)


def test_double_backward_is_a_clear_error(gen: torch.Generator) -> None:
    x = torch.rand(1, 1, 5, 5, generator=gen, dtype=torch.float64, requires_grad=True)
    params = random_boxes(1, 1, 5, 5, gen)
    (gx,) = torch.autograd.grad(box_conv2d(x, *params).sum(), x, create_graph=True)
    with pytest.raises(RuntimeError, match="once_differentiable|does not require grad"):
        torch.autograd.grad(gx.sum(), x)


def test_module_trains(gen: torch.Generator) -> None:
    torch.manual_seed(0)
    layer = BoxConv2d(3, 2, (16, 16))
    assert repr(layer) == "BoxConv2d(in_channels=3, num_filters=2, normalized=True)"
    x = torch.rand(2, 3, 16, 16, generator=gen)
    layer(x).square().mean().backward()
    for p in (layer.x_min, layer.x_max, layer.y_min, layer.y_max):
        assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0


def test_errors() -> None:
    x = torch.rand(1, 2, 4, 4)
    z = torch.zeros(2, 3)
    with pytest.raises(RuntimeError, match=r"box_conv2d\(\): expected x_min of shape \(C, F\) = \(2, F\)"):
        box_conv2d(x, torch.zeros(3, 3), z, z, z)
    with pytest.raises(RuntimeError, match=r"expected x_max >= x_min - 1"):
        box_conv2d(x, z, z - 2, z, z)
    with pytest.raises(RuntimeError, match=r"expected y_min to be finite"):
        box_conv2d(x, z, z, z + float("nan"), z)
    with pytest.raises(RuntimeError, match=r"BoxConv2d\(\): expected num_filters to be an int >= 1"):
        BoxConv2d(2, 0, (8, 8))
    with pytest.raises(RuntimeError, match=r"BoxConv2d\(\): expected in_channels to be an int >= 1, but got True"):
        BoxConv2d(True, 2, (8, 8))
    nchw = r"box_conv2d\(\): expected input of shape \(N, C, H, W\), but got "
    with pytest.raises(RuntimeError, match=nchw + r"\[2, 4, 4\]"):
        box_conv2d(x[0], z, z, z, z)
    with pytest.raises(RuntimeError, match=r"box_conv2d\(\): expected input to be floating, but got torch.int64"):
        box_conv2d(x.long(), z, z, z, z)
    with pytest.raises(RuntimeError, match=nchw + "list"):
        box_conv2d([[1.0]], z, z, z, z)
