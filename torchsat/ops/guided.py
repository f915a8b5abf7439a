"""Fake kernels and autograd of the fused guided filter, ``_guided_filter`` and ``_guided_filter_backward``.

``torchsat.guided_filter`` takes these CPU kernels where they apply (see its docstring) and the
composition of ``box_filter`` calls elsewhere; the double backward goes through that composition.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from torchsat import _checks
from torchsat.ops._common import _lib

FUSED_BORDERS = ("zeros", "zero", "normalize", "reflect", "symmetric")


def check_args(guide: Tensor, input: Tensor, radius: float, eps: Tensor, border: str, fn: str) -> None:
    """The checks of the C++ ``check_guided_args``, word for word."""
    if guide.dim() != 4 or input.dim() != 4:
        _checks.fail(
            fn,
            f"expected guide and input of 4 dimensions (N, C, H, W), but got shapes {list(guide.shape)} and "
            f"{list(input.shape)}",
        )
    if guide.shape[1] not in (1, 3):
        _checks.fail(fn, f"expected guide with 1 or 3 channels, but got {guide.shape[1]}")
    if guide.shape[0] != input.shape[0] or guide.shape[2:] != input.shape[2:]:
        _checks.fail(
            fn,
            f"expected guide and input with the same N, H and W, but got shapes {list(guide.shape)} and "
            f"{list(input.shape)}",
        )
    if guide.dtype not in (torch.float32, torch.float64) or input.dtype != guide.dtype:
        _checks.fail(
            fn, f"expected guide and input both float32 or both float64, but got {guide.dtype} and {input.dtype}"
        )
    if input.device != guide.device or eps.device != guide.device:
        _checks.fail(fn, "expected guide, input and eps on one device")
    if not math.isfinite(radius) or radius < 0:
        _checks.fail(fn, f"expected radius to be finite and >= 0, but got {radius}")
    k1 = math.floor(radius) + 1
    if not (k1 < guide.shape[2] and k1 < guide.shape[3]):
        _checks.fail(
            fn,
            f"expected floor(radius) + 1 < H and W, but got radius {radius} for H, W = "
            f"{guide.shape[2]}, {guide.shape[3]}",
        )
    if eps.dim() != 1 or eps.shape[0] != guide.shape[0] or not eps.dtype.is_floating_point:
        _checks.fail(
            fn,
            f"expected eps to be a floating tensor of shape (N,) = ({guide.shape[0]},), but got {eps.dtype} of shape "
            f"{list(eps.shape)}",
        )
    if border not in FUSED_BORDERS:
        _checks.fail(fn, "border must be one of 'zeros', 'normalize', 'reflect', 'symmetric'")


@torch.library.register_fake("torchsat::_guided_filter")
def _guided_filter_fake(guide, input, radius, eps, border="reflect"):
    check_args(guide, input, radius, eps, border, "_guided_filter")
    return torch.empty(input.shape, dtype=input.dtype, device=input.device)


@torch.library.register_fake("torchsat::_guided_filter_backward")
def _guided_filter_backward_fake(grad, guide, input, radius, eps, border, output_mask):
    check_args(guide, input, radius, eps, border, "_guided_filter_backward")
    if grad.shape != input.shape or grad.dtype != input.dtype:
        _checks.fail(
            "_guided_filter_backward",
            f"expected grad of the input's shape and dtype, but got {grad.dtype} of shape {list(grad.shape)}",
        )

    def result(t: Tensor, wanted: bool) -> Tensor:
        return torch.empty(t.shape if wanted else (0,), dtype=t.dtype, device=t.device)

    return result(guide, output_mask[0]), result(input, output_mask[1]), result(eps, output_mask[2])


def _setup_context(ctx, inputs, output) -> None:
    guide, input, radius, eps, border = (*inputs, "reflect")[:5]  # the dispatcher drops a default border
    ctx.save_for_backward(guide, input, eps)
    ctx.radius, ctx.border = radius, border


def _backward(ctx, grad: Tensor):
    guide, input, eps = ctx.saved_tensors
    needs = ctx.needs_input_grad
    need_g, need_p, need_e = needs[0], needs[1], needs[3]
    grads = [None] * len(needs)
    if need_g or need_p or need_e:
        g_guide, g_input, g_eps = _lib._guided_filter_backward(
            grad.contiguous(), guide, input, ctx.radius, eps, ctx.border, [need_g, need_p, need_e]
        )
        grads[0], grads[1], grads[3] = (
            (g_guide if need_g else None),
            (g_input if need_p else None),
            g_eps if need_e else None,
        )
    return tuple(grads)


torch.library.register_autograd("torchsat::_guided_filter", _backward, setup_context=_setup_context)


def _backward_setup_context(ctx, inputs, output) -> None:
    grad, guide, input, radius, eps, border, mask = inputs
    ctx.save_for_backward(grad, guide, input, eps)
    ctx.radius, ctx.border, ctx.mask = radius, border, mask


def _backward_backward(ctx, *grads: Tensor):
    # the gradient of the gradient, through the composed filter (torchsat.guided)
    from torchsat.guided import composed

    saved = ctx.saved_tensors
    with torch.enable_grad():
        grad, guide, input, eps = (t.detach().requires_grad_() for t in saved)
        out = composed(guide, input, ctx.radius, eps.view(-1, 1, 1, 1), ctx.border)
        first = torch.autograd.grad(out, (guide, input, eps), grad, create_graph=True)
        pairs = [(f, g) for f, g, m in zip(first, grads, ctx.mask) if m and g is not None and f.requires_grad]
        leaves = (grad, guide, input, eps)
        if not pairs:
            return None, None, None, None, None, None, None
        second = torch.autograd.grad([f for f, _ in pairs], leaves, [g for _, g in pairs], allow_unused=True)
    wanted = ctx.needs_input_grad
    g_grad, g_guide, g_input, g_eps = (
        s if w else None for s, w in zip(second, (wanted[0], wanted[1], wanted[2], wanted[4]))
    )
    return g_grad, g_guide, g_input, None, g_eps, None, None


torch.library.register_autograd(
    "torchsat::_guided_filter_backward", _backward_backward, setup_context=_backward_setup_context
)
