"""The fused CPU guided filter (``_guided_filter``, ``_guided_filter_backward``) against the composed
one (``torchsat.guided.composed``: two ``box_filter`` calls, float64 tables, autograd), at every
SIMD level, and the route ``torchsat.guided_filter`` takes."""

from __future__ import annotations

import pytest
import torch
from torch.profiler import ProfilerActivity, profile

import torchsat
from torchsat.guided import composed

_lib = torch.ops.torchsat
BORDERS = ["reflect", "symmetric", "normalize", "zeros"]


def _case(gen, n, cg, c, h, w, dtype=torch.float64):
    guide = torch.rand(n, cg, h, w, generator=gen, dtype=dtype)
    x = torch.rand(n, c, h, w, generator=gen, dtype=dtype)
    eps = torch.rand(n, generator=gen, dtype=dtype) * 0.05 + 1e-3
    return guide, x, eps


def _composed_grads(guide, x, eps, r, border, grad):
    g, p, e = (t.detach().clone().requires_grad_() for t in (guide, x, eps))
    out = composed(g, p, r, e.view(-1, 1, 1, 1), border)
    return out.detach(), torch.autograd.grad(out, (g, p, e), grad)


@pytest.mark.parametrize("border", BORDERS)
@pytest.mark.parametrize("cg, c", [(1, 1), (1, 3), (3, 3), (3, 2)], ids=str)
@pytest.mark.parametrize("shape, r", [((9, 13), 0.0), ((9, 13), 0.4), ((10, 11), 2.0), ((17, 12), 3.7), ((9, 19), 7.0)])
def test_fused_matches_composed(simd_level, border, cg, c, shape, r, gen) -> None:
    guide, x, eps = _case(gen, 2, cg, c, *shape)
    grad = torch.randn(x.shape, generator=gen, dtype=x.dtype)
    ref, (r_g, r_p, r_e) = _composed_grads(guide, x, eps, r, border, grad)
    torch.testing.assert_close(_lib._guided_filter(guide, x, r, eps, border), ref, rtol=0, atol=1e-12)
    g_g, g_p, g_e = _lib._guided_filter_backward(grad, guide, x, r, eps, border, [True, True, True])
    torch.testing.assert_close(g_g, r_g, rtol=0, atol=1e-11)
    torch.testing.assert_close(g_p, r_p, rtol=0, atol=1e-11)
    torch.testing.assert_close(g_e, r_e, rtol=1e-10, atol=1e-10)
    # each output alone, and none
    for k, want in enumerate((g_g, g_p, g_e)):
        mask = [i == k for i in range(3)]
        torch.testing.assert_close(_lib._guided_filter_backward(grad, guide, x, r, eps, border, mask)[k], want)
    assert all(t.numel() == 0 for t in _lib._guided_filter_backward(grad, guide, x, r, eps, border, [False] * 3))


@pytest.mark.parametrize("threads", [1, 2, 3])
def test_bands_and_samples(threads, gen) -> None:
    """Bands of rows per sample (their halos made twice) and eps gradients summed over bands."""
    guide, x, eps = _case(gen, 3, 3, 2, 300, 67)
    grad = torch.randn(x.shape, generator=gen, dtype=x.dtype)
    ref, (r_g, r_p, r_e) = _composed_grads(guide, x, eps, 8.0, "reflect", grad)
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        out = _lib._guided_filter(guide, x, 8.0, eps, "reflect")
        g_g, g_p, g_e = _lib._guided_filter_backward(grad, guide, x, 8.0, eps, "reflect", [True, True, True])
    finally:
        torch.set_num_threads(before)
    torch.testing.assert_close(out, ref, rtol=0, atol=1e-12)
    torch.testing.assert_close(g_g, r_g, rtol=0, atol=1e-11)
    torch.testing.assert_close(g_p, r_p, rtol=0, atol=1e-11)
    torch.testing.assert_close(g_e, r_e, rtol=1e-10, atol=1e-9)


def test_float32_against_float64(simd_level, gen) -> None:
    guide, x, eps = _case(gen, 1, 3, 3, 96, 80, torch.float32)
    out = _lib._guided_filter(guide, x, 5.0, eps, "reflect")
    ref = composed(guide.double(), x.double(), 5.0, eps.double().view(-1, 1, 1, 1), "reflect")
    assert out.dtype == torch.float32
    err = float((out.double() - ref).abs().max())
    assert err < 2e-6, err  # float64 inside: the float32 rounding of the output and little more


def test_autograd_and_double_backward(gen) -> None:
    guide, x, eps = (t.requires_grad_() for t in _case(gen, 2, 3, 2, 7, 8))
    for border in BORDERS:
        fn = lambda g, p, e, border=border: _lib._guided_filter(g, p, 1.6, e, border)  # noqa: E731
        assert torch.autograd.gradcheck(fn, (guide, x, eps))
    # the double backward goes through the composed filter: one small case per border kind
    guide, x = (t[:1, :, :5, :6].detach().requires_grad_() for t in (guide, x[:, :1]))
    eps = eps[:1].detach().requires_grad_()
    for border in ("reflect", "normalize"):
        fn = lambda g, p, e, border=border: _lib._guided_filter(g, p, 1.6, e, border)  # noqa: E731
        assert torch.autograd.gradgradcheck(fn, (guide, x, eps))
    gray = guide[:, :1].detach().clone().requires_grad_()
    assert torch.autograd.gradgradcheck(lambda g: torchsat.guided_filter(g, g, 2, 1e-2), (gray,))


def test_opcheck(gen) -> None:
    guide, x, eps = _case(gen, 2, 3, 2, 9, 10)
    grad = torch.randn(x.shape, generator=gen, dtype=x.dtype)
    torch.library.opcheck(_lib._guided_filter, (guide, x, 2.5, eps, "normalize"))
    torch.library.opcheck(_lib._guided_filter, (guide.requires_grad_(), x, 2.5, eps.requires_grad_(), "reflect"))
    torch.library.opcheck(
        _lib._guided_filter_backward, (grad, guide.detach(), x, 2.5, eps.detach(), "symmetric", [True, False, True])
    )


def _ops(fn) -> set[str]:
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        fn()
    return {e.key for e in prof.key_averages()}


def test_route(gen) -> None:
    """guided_filter takes the fused kernel where it applies and the composition elsewhere, with one result."""
    guide, x, _ = _case(gen, 1, 3, 3, 12, 12, torch.float32)
    fused = "torchsat::_guided_filter"
    assert fused in _ops(lambda: torchsat.guided_filter(guide, x, 2, 1e-2))
    assert fused in _ops(lambda: torchsat.guided_filter(guide, x, 2, torch.tensor([1e-2])))
    assert fused in _ops(lambda: torchsat.nn.GuidedFilter(2, 1e-2)(guide, x))  # a 0-d radius buffer
    others = {
        "circular border": lambda: torchsat.guided_filter(guide, x, 2, 1e-2, border="circular"),
        "radius map": lambda: torchsat.guided_filter(guide, x, torch.full((1, 1, 12, 12), 2.0), 1e-2),
        "radius needing a gradient": lambda: torchsat.guided_filter(
            guide, x, torch.tensor(2.0, requires_grad=True), 1e-2
        ),
        "learnable module": lambda: torchsat.nn.GuidedFilter(2, 1e-2, learnable=True)(guide, x),
        "subsample": lambda: torchsat.guided_filter(guide, x, 2, 1e-2, subsample=2),
        "window wider than the image": lambda: torchsat.guided_filter(guide, x, 11, 1e-2),
        "two guide channels": lambda: torchsat.guided_filter(guide[:, :2], x, 2, 1e-2),
        "vmap": lambda: torch.vmap(lambda g: torchsat.guided_filter(g, g, 2, 1e-2))(guide.unsqueeze(1)),
    }
    for name, call in others.items():
        assert fused not in _ops(call), name
    # float16 promotes to itself: composed; float16 with float32 promotes to float32: fused
    assert fused in _ops(lambda: torchsat.guided_filter(guide.half(), x, 2, 1e-2))
    d = guide.double()
    torch.testing.assert_close(
        torchsat.guided_filter(d, d, 2.5, 1e-2), composed(d, d, 2.5, torch.tensor(1e-2, dtype=torch.float64), "reflect")
    )


def test_layouts_and_empty(gen) -> None:
    guide, x, eps = _case(gen, 2, 3, 3, 11, 14)
    ref = _lib._guided_filter(guide, x, 2.0, eps, "reflect")
    cl = _lib._guided_filter(
        guide.to(memory_format=torch.channels_last), x.transpose(-1, -2).contiguous().transpose(-1, -2), 2.0, eps
    )
    torch.testing.assert_close(cl, ref, rtol=0, atol=0)
    empty = _lib._guided_filter(guide, x[:, :0], 2.0, eps, "reflect")
    assert empty.shape == (2, 0, 11, 14)
    g_g, g_p, g_e = _lib._guided_filter_backward(empty, guide, x[:, :0], 2.0, eps, "reflect", [True, True, True])
    assert g_g.shape == guide.shape and not g_g.any() and g_p.shape == (2, 0, 11, 14) and not g_e.any()
    none = _lib._guided_filter(guide[:0], x[:0], 2.0, eps[:0], "reflect")
    assert none.shape == (0, 3, 11, 14)


def test_errors(gen) -> None:
    guide, x, eps = _case(gen, 2, 3, 3, 8, 9)
    cases = [
        ((guide[:, :2], x, 2.0, eps, "reflect"), r"expected guide with 1 or 3 channels, but got 2"),
        ((guide, x[:, :, :7], 2.0, eps, "reflect"), r"expected guide and input with the same N, H and W"),
        ((guide, x.float(), 2.0, eps, "reflect"), r"expected guide and input both float32 or both float64"),
        ((guide, x, -1.0, eps, "reflect"), r"expected radius to be finite and >= 0, but got -1"),
        ((guide, x, float("nan"), eps, "reflect"), r"expected radius to be finite and >= 0, but got nan"),
        ((guide, x, 7.0, eps, "reflect"), r"expected floor\(radius\) \+ 1 < H and W, but got radius 7"),
        ((guide, x, 2.0, eps[:1], "reflect"), r"expected eps to be a floating tensor of shape \(N,\) = \(2,\)"),
        ((guide, x, 2.0, eps, "circular"), r"border must be one of 'zeros', 'normalize', 'reflect', 'symmetric'"),
        ((guide, x, 2.0, eps, "mirror"), r"border must be one of"),
    ]
    for args, message in cases:
        with pytest.raises(RuntimeError, match=r"_guided_filter\(\): " + message):
            _lib._guided_filter(*args)
    with pytest.raises(RuntimeError, match=r"_guided_filter\(\): expected eps to be finite and > 0, but got 0"):
        _lib._guided_filter(guide, x, 2.0, torch.zeros(2, dtype=torch.float64), "reflect")
    with pytest.raises(RuntimeError, match=r"_guided_filter_backward\(\): expected grad of the input's shape"):
        _lib._guided_filter_backward(x[:, :1], guide, x, 2.0, eps, "reflect", [True, True, True])
    # guided_filter's own checks come first, in its words
    with pytest.raises(RuntimeError, match=r"guided_filter\(\): expected eps to be finite and > 0"):
        torchsat.guided_filter(guide, x, 2, -1.0)


def test_finite_for_flat_and_extreme_inputs() -> None:
    """A flat guide (zero variance), huge and tiny values: finite output and gradients."""
    for scale in (1e-150, 1.0, 1e150):
        guide = torch.full((1, 3, 10, 10), 0.5 * scale, dtype=torch.float64)
        x = torch.rand(1, 2, 10, 10, dtype=torch.float64) * scale
        eps = torch.tensor([1e-2 * scale * scale or 1e-300], dtype=torch.float64)
        out = _lib._guided_filter(guide, x, 2.0, eps, "reflect")
        assert torch.isfinite(out).all(), scale
        grads = _lib._guided_filter_backward(torch.ones_like(x), guide, x, 2.0, eps, "reflect", [True, True, False])
        assert all(torch.isfinite(g).all() for g in grads[:2]), scale
