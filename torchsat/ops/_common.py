"""What the operator registrations share: the op sets, dtypes, border names and argument checks."""

from __future__ import annotations

import dataclasses
from typing import Any

import torch
from torch import Tensor

from torchsat import _checks

_lib = torch.ops.torchsat


@dataclasses.dataclass(frozen=True)
class _OpSet:
    """The operators an autograd formula calls: the public ones, or their device-generic twins."""

    box_sample: Any
    box_sample_backward: Any
    box_filter: Any
    box_filter_backward: Any
    glossy_lookup_backward: Any


_NATIVE = _OpSet(
    _lib.box_sample, _lib._box_sample_backward, _lib.box_filter, _lib._box_filter_backward, _lib._glossy_lookup_backward
)


_GENERIC = _OpSet(
    _lib._box_sample_generic,
    _lib._box_sample_backward_generic,
    _lib._box_filter_generic,
    _lib._box_filter_backward_generic,
    _lib._glossy_lookup_backward_generic,
)


_FLOATING_TO_F32 = (torch.float16, torch.bfloat16, torch.float32)


_INTEGRAL = (torch.uint8, torch.int8, torch.int16, torch.int32, torch.int64, torch.bool)


ALGORITHMS = _checks.ALGORITHMS


# The border names and their rule live with the other argument checks (torchsat._checks).
BORDERS, BORDER_ALIASES, _check_border = _checks.BORDERS, _checks.BORDER_ALIASES, _checks.border


def sat_result_dtype(in_dtype: torch.dtype, dtype: torch.dtype | None) -> torch.dtype:
    """Output dtype of ``sat`` for an input dtype and an optional requested dtype (C++ mirror).

    Args:
        in_dtype: the input's dtype.
        dtype: the requested output dtype, or None for the default.

    Returns:
        float32 for float16, bfloat16 and float32 input, float64 for float64, int64 for integers
        and bool; ``dtype`` when it is that default or float64 above a float32 or int64 default.

    Raises:
        RuntimeError: for complex input or an output dtype ``sat`` cannot give.

    Example:
        >>> sat_result_dtype(torch.uint8, None), sat_result_dtype(torch.float16, torch.float64)
        (torch.int64, torch.float64)
    """
    if in_dtype.is_complex:
        raise RuntimeError(f"sat(): expected input to be a real floating, integer or bool tensor, but got {in_dtype}")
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
    raise RuntimeError(f"sat(): dtype must be None, {default}{also} for input dtype {in_dtype}, but got {dtype}")


def _check_algorithm(algorithm: str) -> None:
    _checks.algorithm(algorithm, "sat")


def _check_image_dims(input: Tensor, fn: str) -> None:
    """At least the two image dimensions ``(..., H, W)`` (the C++ operators' rule and wording)."""
    if input.dim() < 2:
        _checks.fail(
            fn,
            f"expected input with at least 2 dimensions (..., H, W), but got {input.dim()} dimension(s) with shape "
            f"{list(input.shape)}",
        )


def _check_sat_input(input: Tensor) -> None:
    _check_image_dims(input, "sat")


def _check_sat_grad(grad: Tensor) -> None:
    if grad.dim() < 2 or grad.shape[-1] < 1 or grad.shape[-2] < 1:
        raise RuntimeError(
            "_sat_backward(): expected grad with at least 2 dimensions (..., H+1, W+1) and H+1, W+1 >= 1, "
            f"but got shape {list(grad.shape)}"
        )
    if grad.dtype not in (torch.float32, torch.float64):
        raise RuntimeError(f"_sat_backward(): expected grad of dtype float32 or float64, but got {grad.dtype}")


def _expandable(shape, target) -> bool:
    """Whether ``shape`` expands to ``target`` (the C++ ``at::is_expandable_to``)."""
    return len(shape) <= len(target) and all(s in (1, t) for s, t in zip(reversed(shape), reversed(target)))


def _nonempty(t: Tensor | None) -> bool:
    return t is not None and t.numel() > 0

