"""Fake kernels and autograd of ``sat`` and ``_sat_backward``."""

from __future__ import annotations

import torch
from torch import Tensor

from torchsat import _func
from torchsat.ops._common import _check_algorithm, _check_sat_grad, _check_sat_input, _lib, sat_result_dtype


def _sat_fake(input: Tensor, dtype: torch.dtype | None = None, algorithm: str = "auto") -> Tensor:
    _check_sat_input(input)
    out_dtype = sat_result_dtype(input.dtype, dtype)
    _check_algorithm(algorithm)
    *lead, h, w = input.shape
    # a channels-last input gives a channels-last table
    return torch.empty(
        (*lead, h + 1, w + 1), dtype=out_dtype, device=input.device, memory_format=_func.memory_format(input)
    )


torch.library.register_fake("torchsat::sat")(_sat_fake)


def _sat_out_fake(input: Tensor, dtype: torch.dtype | None = None, algorithm: str = "auto", *, out: Tensor) -> None:
    table = _sat_fake(input, dtype, algorithm)
    if out.dtype != table.dtype:
        raise RuntimeError(
            f"sat(): expected out of dtype {table.dtype} (the table's dtype for input dtype {input.dtype}), "
            f"but got {out.dtype}"
        )
    torch._check(
        out.shape == table.shape,
        lambda: f"sat(): expected out of shape {tuple(table.shape)}, but got {tuple(out.shape)}",
    )


torch.library.register_fake("torchsat::sat.out")(_sat_out_fake)


def _sat_backward_fake(grad: Tensor) -> Tensor:
    _check_sat_grad(grad)
    *lead, h1, w1 = grad.shape
    fmt = _func.memory_format(grad)
    return torch.empty((*lead, h1 - 1, w1 - 1), dtype=grad.dtype, device=grad.device, memory_format=fmt)


torch.library.register_fake("torchsat::_sat_backward")(_sat_backward_fake)


def _sat_setup_context(ctx, inputs, output) -> None:
    input, _dtype, algorithm = inputs
    ctx.input_dtype = input.dtype
    ctx.algorithm = algorithm
    ctx.channels_last = _func.is_channels_last(input)


def _sat_backward_formula(ctx, grad: Tensor):
    if not ctx.needs_input_grad[0]:
        return None, None, None
    # _sat_backward keeps grad's layout: a channels-last input gets a channels-last gradient
    grad = _func.to_channels_last(grad.to(torch.promote_types(grad.dtype, torch.float32)), ctx.channels_last)
    return _lib._sat_backward(grad).to(ctx.input_dtype), None, None


def _sat_jvp(ctx, inputs, output, t_input, *_):
    # linear in the input
    input, dtype, algorithm = inputs
    return None if t_input is None else _lib.sat(t_input, dtype, algorithm).to(output.dtype)


def _sat_vmap(info, in_dims, input, dtype, algorithm):
    return _lib.sat(input.movedim(in_dims[0], 0), dtype, algorithm), 0


_func.register_autograd(
    "torchsat::sat", _sat_backward_formula, setup_context=_sat_setup_context, jvp=_sat_jvp, vmap=_sat_vmap
)


def _sat_backward_setup_context(ctx, inputs, output) -> None:
    (grad,) = inputs
    ctx.grad_dtype = grad.dtype


def _sat_backward_backward(ctx, gg: Tensor):
    # _sat_backward is linear; its adjoint is sat itself.
    if not ctx.needs_input_grad[0]:
        return None
    return _lib.sat.default(gg.to(ctx.grad_dtype)).to(ctx.grad_dtype)


def _sat_backward_jvp(ctx, inputs, output, t_grad):
    return None if t_grad is None else _lib._sat_backward(t_grad.to(output.dtype))


def _sat_backward_vmap(info, in_dims, grad):
    return _lib._sat_backward(grad.movedim(in_dims[0], 0)), 0


_func.register_autograd(
    "torchsat::_sat_backward",
    _sat_backward_backward,
    setup_context=_sat_backward_setup_context,
    jvp=_sat_backward_jvp,
    vmap=_sat_backward_vmap,
)
