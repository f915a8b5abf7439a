"""Fake kernels and autograd of the fused box convolution, ``_box_conv2d`` and ``_box_conv2d_backward``.

``torchsat.nn.box_conv2d`` takes these CPU kernels for float32 and float64 images and the
``box_sample`` composition elsewhere. Double backward is not supported (a clear error).
"""

from __future__ import annotations

import torch
from torch import Tensor

from torchsat import _checks
from torchsat.ops._common import _lib


def check_args(input: Tensor, params: Tensor, fn: str) -> None:
    """The checks of the C++ ``check_box_conv_args``, word for word."""
    if input.dim() != 4:
        _checks.fail(fn, f"expected input of shape (N, C, H, W), but got {list(input.shape)}")
    if input.dtype not in (torch.float32, torch.float64):
        _checks.fail(fn, f"expected input of dtype float32 or float64, but got {input.dtype}")
    if params.dim() != 3 or params.shape[0] != input.shape[1] or params.shape[2] != 4:
        _checks.fail(fn, f"expected params of shape (C, F, 4) = ({input.shape[1]}, F, 4), but got {list(params.shape)}")
    if not params.dtype.is_floating_point or params.device != input.device:
        _checks.fail(fn, "expected params to be a floating tensor on the device of input")


@torch.library.register_fake("torchsat::_box_conv2d")
def _box_conv2d_fake(input, params, normalized):
    check_args(input, params, "_box_conv2d")
    n, c, h, w = input.shape
    return input.new_empty((n, c * params.shape[1], h, w))


@torch.library.register_fake("torchsat::_box_conv2d_backward")
def _box_conv2d_backward_fake(grad, input, params, normalized, output_mask):
    check_args(input, params, "_box_conv2d_backward")
    n, c, h, w = input.shape
    shape = [n, c * params.shape[1], h, w]
    if list(grad.shape) != shape or grad.dtype != input.dtype:
        _checks.fail(
            "_box_conv2d_backward",
            f"expected grad of shape {shape} and the input's dtype, but got {grad.dtype} of shape {list(grad.shape)}",
        )
    return (
        input.new_empty(input.shape if output_mask[0] else (0,)),
        params.new_empty(params.shape if output_mask[1] else (0,)),
    )


def _setup_context(ctx, inputs, output) -> None:
    input, params, normalized = inputs
    ctx.save_for_backward(input, params)
    ctx.normalized = normalized


def _backward(ctx, grad: Tensor):
    input, params = ctx.saved_tensors
    need_x, need_p = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
    if not (need_x or need_p):
        return None, None, None
    g_x, g_p = _lib._box_conv2d_backward(grad.contiguous(), input, params, ctx.normalized, [need_x, need_p])
    return (g_x if need_x else None), (g_p if need_p else None), None


torch.library.register_autograd("torchsat::_box_conv2d", _backward, setup_context=_setup_context)


def _no_double_backward(ctx, *grads):
    raise RuntimeError("box_conv2d(): double backward is not supported (once_differentiable)")


torch.library.register_autograd(
    "torchsat::_box_conv2d_backward", _no_double_backward, setup_context=lambda ctx, inputs, output: None
)
