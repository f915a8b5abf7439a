"""Fake kernels and autograd formulas of the ``torch.ops.torchsat`` operators.

The schemas and CPU kernels are registered in C++ (``csrc/``). Here every operator, backward
operators included, gets a fake (meta) kernel whose checks mirror the C++ ``TORCH_CHECK``
messages, and the differentiable ones get an autograd formula whose backward calls only
registered operators, so that double backward, ``torch.compile`` and ``torch.export`` work.
"""

from __future__ import annotations

import torch
from torch import Tensor

_lib = torch.ops.torchsat

_FLOATING_TO_F32 = (torch.float16, torch.bfloat16, torch.float32)
_INTEGRAL = (torch.uint8, torch.int8, torch.int16, torch.int32, torch.int64, torch.bool)
_ALGORITHMS = ("auto", "doubling")
BORDERS = ("zero", "normalize", "replicate", "reflect", "wrap")


def sat_result_dtype(in_dtype: torch.dtype, dtype: torch.dtype | None) -> torch.dtype:
    """Output dtype of ``sat`` for an input dtype and an optional requested dtype (C++ mirror)."""
    if in_dtype.is_complex:
        raise RuntimeError(
            f"sat(): expected input to be a real floating, integer or bool tensor, but got {in_dtype}"
        )
    if in_dtype in _FLOATING_TO_F32:
        default = torch.float32
    elif in_dtype == torch.float64:
        default = torch.float64
    elif in_dtype in _INTEGRAL:
        default = torch.int64
    else:
        raise RuntimeError(
            "sat(): expected input dtype float16, bfloat16, float32, float64, uint8, int8, int16, int32, "
            f"int64 or bool, but got {in_dtype}"
        )
    if dtype is None or dtype == default:
        return default
    if default in (torch.float32, torch.int64) and dtype == torch.float64:
        return dtype
    also = "" if default == torch.float64 else " or torch.float64"
    raise RuntimeError(
        f"sat(): dtype must be None, {default}{also} for input dtype {in_dtype}, but got {dtype}"
    )


def _check_algorithm(algorithm: str) -> None:
    if algorithm not in _ALGORITHMS:
        raise RuntimeError(f"sat(): algorithm must be 'auto' or 'doubling', but got '{algorithm}'")


def _check_sat_input(input: Tensor) -> None:
    if input.dim() < 2:
        raise RuntimeError(
            "sat(): expected input with at least 2 dimensions (..., H, W), but got "
            f"{input.dim()} dimension(s) with shape {list(input.shape)}"
        )


def _check_sat_grad(grad: Tensor) -> None:
    if grad.dim() < 2 or grad.shape[-1] < 1 or grad.shape[-2] < 1:
        raise RuntimeError(
            "_sat_backward(): expected grad with at least 2 dimensions (..., H+1, W+1) and H+1, W+1 >= 1, "
            f"but got shape {list(grad.shape)}"
        )
    if grad.dtype not in (torch.float32, torch.float64):
        raise RuntimeError(f"_sat_backward(): expected grad of dtype float32 or float64, but got {grad.dtype}")


# --------------------------------------------------------------------------------------- sat
def _sat_fake(input: Tensor, dtype: torch.dtype | None = None, algorithm: str = "auto") -> Tensor:
    _check_sat_input(input)
    out_dtype = sat_result_dtype(input.dtype, dtype)
    _check_algorithm(algorithm)
    *lead, h, w = input.shape
    return input.new_empty((*lead, h + 1, w + 1), dtype=out_dtype)


torch.library.register_fake("torchsat::sat")(_sat_fake)


def _sat_backward_fake(grad: Tensor) -> Tensor:
    _check_sat_grad(grad)
    *lead, h1, w1 = grad.shape
    return grad.new_empty((*lead, h1 - 1, w1 - 1))


torch.library.register_fake("torchsat::_sat_backward")(_sat_backward_fake)


def _sat_setup_context(ctx, inputs, output) -> None:
    input, _dtype, algorithm = inputs
    ctx.input_dtype = input.dtype
    ctx.algorithm = algorithm


def _sat_backward_formula(ctx, grad: Tensor):
    if not ctx.needs_input_grad[0]:
        return None, None, None
    g = _lib._sat_backward(grad.to(torch.promote_types(grad.dtype, torch.float32)))
    return g.to(ctx.input_dtype), None, None


torch.library.register_autograd("torchsat::sat", _sat_backward_formula, setup_context=_sat_setup_context)


def _sat_backward_setup_context(ctx, inputs, output) -> None:
    (grad,) = inputs
    ctx.grad_dtype = grad.dtype


def _sat_backward_backward(ctx, gg: Tensor):
    # _sat_backward is linear; its adjoint is sat itself.
    if not ctx.needs_input_grad[0]:
        return None
    return _lib.sat(gg.to(ctx.grad_dtype)).to(ctx.grad_dtype)


torch.library.register_autograd(
    "torchsat::_sat_backward", _sat_backward_backward, setup_context=_sat_backward_setup_context
)
