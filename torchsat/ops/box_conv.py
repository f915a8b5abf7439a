"""Fake kernels and autograd of the fused box convolution, ``_box_conv2d`` and ``_box_conv2d_backward``.

``torchsat.nn.box_conv2d`` takes these CPU kernels for float32 and float64 images and the
``box_sample`` composition elsewhere. ``torch.func`` transforms work on the CPU: ``vmap`` folds the
batch into the channels, forward mode has ``_box_conv2d_jvp`` for the edges. Double backward is
not supported (a clear error).
"""

from __future__ import annotations

import torch
from torch import Tensor

from torchsat import _checks, _func
from torchsat._func import add, batch_first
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


@torch.library.register_fake("torchsat::_box_conv2d_jvp")
def _box_conv2d_jvp_fake(input, params, t_params, normalized):
    check_args(input, params, "_box_conv2d_jvp")
    if t_params.shape != params.shape or not t_params.dtype.is_floating_point:
        _checks.fail(
            "_box_conv2d_jvp",
            f"expected t_params to be a floating tensor of the params shape {list(params.shape)}, but got "
            f"{list(t_params.shape)}",
        )
    n, c, h, w = input.shape
    return input.new_empty((n, c * params.shape[1], h, w))


# ------------------------------------------------------------------------ vmap: the batch as channels
# A vmapped batch of B samples folds into the channels, (B, N, C, H, W) -> (N, B C, H, W), and the
# boxes (B, C, F, 4) -> (B C, F, 4): one call for every combination of batched arguments, the edge
# gradients per sample.
def _channels(x: Tensor, bdim: int | None, b: int) -> Tensor:
    x = batch_first(x, bdim, b)
    return x.transpose(0, 1).reshape(x.shape[1], b * x.shape[2], *x.shape[3:])


def _boxes(p: Tensor, bdim: int | None, b: int) -> Tensor:
    return batch_first(p, bdim, b).reshape(-1, *p.shape[-2:])


def _unchannels(y: Tensor, b: int) -> Tensor:
    return y.view(y.shape[0], b, y.shape[1] // b, *y.shape[2:]).transpose(0, 1)


def _vmap(info, in_dims, input, params, normalized):
    b = info.batch_size
    out = _lib._box_conv2d(_channels(input, in_dims[0], b), _boxes(params, in_dims[1], b), normalized)
    return _unchannels(out, b), 0


def _backward_vmap(info, in_dims, grad, input, params, normalized, mask):
    b = info.batch_size
    p = _boxes(params, in_dims[2], b)
    g_x, g_p = _lib._box_conv2d_backward(
        _channels(grad, in_dims[0], b), _channels(input, in_dims[1], b), p, normalized, mask
    )
    g_x = _unchannels(g_x, b) if mask[0] else g_x
    g_p = g_p.view(b, -1, *g_p.shape[1:]) if mask[1] else g_p
    return (g_x, g_p), (0 if mask[0] else None, 0 if mask[1] else None)


def _jvp_vmap(info, in_dims, input, params, t_params, normalized):
    b = info.batch_size
    x, p, t = _channels(input, in_dims[0], b), _boxes(params, in_dims[1], b), _boxes(t_params, in_dims[2], b)
    return _unchannels(_lib._box_conv2d_jvp(x, p, t, normalized), b), 0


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


def _jvp(ctx, inputs, output, t_input, t_params, _t_normalized):
    input, params, normalized = inputs
    out = None if t_input is None else _lib._box_conv2d(t_input, params, normalized)
    if t_params is not None:
        out = add(out, _lib._box_conv2d_jvp(input, params, t_params, normalized))
    return out


_func.register_autograd("torchsat::_box_conv2d", _backward, setup_context=_setup_context, jvp=_jvp, vmap=_vmap)


def _no_second_order(ctx, *grads):
    raise RuntimeError("box_conv2d(): double backward is not supported (once_differentiable)")


def _no_second_order_jvp(ctx, inputs, output, *tangents):
    raise NotImplementedError("box_conv2d(): forward-mode derivatives of its gradients are not supported")


for _name, _rule in (("_box_conv2d_backward", _backward_vmap), ("_box_conv2d_jvp", _jvp_vmap)):
    _func.register_autograd(
        f"torchsat::{_name}",
        _no_second_order,
        setup_context=lambda ctx, inputs, output: None,
        jvp=_no_second_order_jvp,
        vmap=_rule,
    )
