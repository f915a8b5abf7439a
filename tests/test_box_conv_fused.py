"""The fused CPU box convolution (``_box_conv2d``, ``_box_conv2d_backward``) against the
``box_sample`` composition (``torchsat._box_conv._BoxConv``, the route off the CPU), at every SIMD
level, with boxes inside, across and beyond the image, integer and fractional edges, sizes 0 and
below one pixel."""

from __future__ import annotations

import pytest
import torch

from torchsat._box_conv import _BoxConv

_lib = torch.ops.torchsat


def _params(gen, c, nf, h, w, kind):
    """(C, F, 4) boxes (x_min, x_max, y_min, y_max) of one kind."""

    def edges(n):
        if kind == "inside":
            lo = (torch.rand(c, nf, generator=gen, dtype=torch.float64) - 0.5) * n
            size = torch.rand(c, nf, generator=gen, dtype=torch.float64) * n / 2 + 0.3
        elif kind == "beyond":  # boxes wider than the image and boxes entirely off it
            lo = (torch.rand(c, nf, generator=gen, dtype=torch.float64) - 0.5) * 6 * n
            size = torch.rand(c, nf, generator=gen, dtype=torch.float64) * 3 * n
        elif kind == "integer":
            lo = torch.randint(-n, n, (c, nf), generator=gen).double()
            size = torch.randint(0, n, (c, nf), generator=gen).double()
        else:  # "small": sizes 0 and below one pixel, in one cell or across two
            lo = (torch.rand(c, nf, generator=gen, dtype=torch.float64) - 0.5) * n
            size = torch.rand(c, nf, generator=gen, dtype=torch.float64) * 0.9
            size[..., 0] = 0.0
        return lo, lo + size - 1

    (x0, x1), (y0, y1) = edges(h), edges(w)
    return torch.stack((x0, x1, y0, y1), -1)


@pytest.mark.parametrize("kind", ["inside", "beyond", "integer", "small"])
@pytest.mark.parametrize("normalized", [True, False])
@pytest.mark.parametrize("shape", [(2, 3, 9, 13), (1, 2, 1, 7), (1, 1, 6, 1), (3, 2, 17, 5)], ids=str)
def test_fused_matches_composition(simd_level, kind, normalized, shape, gen) -> None:
    n, c, h, w = shape
    x = torch.rand(shape, generator=gen, dtype=torch.float64)
    params = _params(gen, c, 3, h, w, kind)
    out = _lib._box_conv2d(x, params, normalized)
    xr, pr = x.clone().requires_grad_(), params.clone().requires_grad_()
    ref = _BoxConv.apply(xr, pr, normalized)
    torch.testing.assert_close(out, ref.detach(), rtol=0, atol=1e-12)
    g = torch.randn(out.shape, generator=gen, dtype=torch.float64)
    r_x, r_p = torch.autograd.grad(ref, (xr, pr), g)
    g_x, g_p = _lib._box_conv2d_backward(g, x, params, normalized, [True, True])
    torch.testing.assert_close(g_x, r_x, rtol=0, atol=1e-11)
    if kind != "integer":  # at integer edges the derivative is one-sided: the two routes may take either side
        torch.testing.assert_close(g_p, r_p, rtol=1e-10, atol=1e-10)
    only_x, none_p = _lib._box_conv2d_backward(g, x, params, normalized, [True, False])
    torch.testing.assert_close(only_x, g_x)
    assert none_p.numel() == 0


def test_float32_and_gradcheck(gen) -> None:
    x = torch.rand(2, 2, 10, 12, generator=gen)
    params = _params(gen, 2, 2, 10, 12, "inside")
    ref = _lib._box_conv2d(x.double(), params, True)
    torch.testing.assert_close(_lib._box_conv2d(x, params.float(), True).double(), ref, rtol=0, atol=1e-6)
    xd = x.double()[:1, :, :6, :7].requires_grad_()
    pd = _params(gen, 2, 2, 6, 7, "inside").requires_grad_()
    for normalized in (True, False):
        assert torch.autograd.gradcheck(lambda a, b, nz=normalized: _lib._box_conv2d(a, b, nz), (xd, pd))


@pytest.mark.parametrize("threads", [1, 2, 3])
def test_threads_are_deterministic(threads, gen) -> None:
    x = torch.rand(3, 4, 20, 21, generator=gen, dtype=torch.float64)
    params = _params(gen, 4, 2, 20, 21, "inside")
    g = torch.randn(3, 8, 20, 21, generator=gen, dtype=torch.float64)
    one = _lib._box_conv2d_backward(g, x, params, True, [True, True])
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        many = _lib._box_conv2d_backward(g, x, params, True, [True, True])
    finally:
        torch.set_num_threads(before)
    assert torch.equal(one[0], many[0]) and torch.equal(one[1], many[1])


def test_opcheck(gen) -> None:
    x = torch.rand(2, 2, 7, 8, generator=gen, dtype=torch.float64)
    params = _params(gen, 2, 3, 7, 8, "inside")
    g = torch.randn(2, 6, 7, 8, generator=gen, dtype=torch.float64)
    torch.library.opcheck(_lib._box_conv2d, (x, params, True))
    torch.library.opcheck(_lib._box_conv2d, (x.requires_grad_(), params.requires_grad_(), False))
    torch.library.opcheck(_lib._box_conv2d_backward, (g, x.detach(), params.detach(), True, [True, True]))


def test_errors(gen) -> None:
    x = torch.rand(1, 2, 5, 5, dtype=torch.float64)
    p = _params(gen, 2, 1, 5, 5, "inside")
    cases = [
        ((x[0], p, True), r"expected input of shape \(N, C, H, W\)"),
        ((x.half(), p, True), r"expected input of dtype float32 or float64, but got torch.float16"),
        ((x, p[:1], True), r"expected params of shape \(C, F, 4\) = \(2, F, 4\)"),
        ((x, p.long(), True), r"expected params to be a floating tensor on the device of input"),
        ((x, p.clone().fill_(float("inf")), True), r"expected params to be finite"),
        ((x, torch.tensor([[[0.0, -2.0, 0.0, 0.0]]] * 2, dtype=torch.float64), True), r"expected x_max >= x_min - 1"),
    ]
    for args, message in cases:
        with pytest.raises(RuntimeError, match=r"_box_conv2d\(\): " + message):
            _lib._box_conv2d(*args)
    with pytest.raises(RuntimeError, match=r"_box_conv2d_backward\(\): expected grad of shape \[1, 2, 5, 5\]"):
        _lib._box_conv2d_backward(x[:, :1], x, p, True, [True, True])


@pytest.mark.parametrize("kind", ["inside", "beyond", "small"])
@pytest.mark.parametrize("normalized", [True, False])
def test_edge_tangents_against_finite_differences(simd_level, kind, normalized, gen) -> None:
    x = torch.rand(2, 2, 8, 9, generator=gen, dtype=torch.float64)
    params = _params(gen, 2, 3, 8, 9, kind)
    params = params + 0.01 * (params.frac() == 0)  # off the integers: no kink within the steps
    params[:, 0, 1::2] += 0.3  # the small kind's boxes of size 0 (not differentiable there) get one
    t = torch.randn(params.shape, generator=gen, dtype=torch.float64)
    got = _lib._box_conv2d_jvp(x, params, t, normalized)
    step = 1e-6
    fd = (_lib._box_conv2d(x, params + step * t, normalized) - _lib._box_conv2d(x, params - step * t, normalized)) / (
        2 * step
    )
    torch.testing.assert_close(got, fd, rtol=1e-6, atol=1e-6)
    torch.library.opcheck(_lib._box_conv2d_jvp, (x, params, t, normalized))
