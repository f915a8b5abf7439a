"""Public functional API of torchsat."""

from __future__ import annotations

import torch
from torch import Tensor

_lib = torch.ops.torchsat


def sat(input: Tensor, *, dtype: torch.dtype | None = None, algorithm: str = "auto") -> Tensor:
    r"""Summed-area table (integral image) of the last two dimensions, with a zero first row/column.

    .. math:: S[..., i, j] = \sum_{a < i} \sum_{b < j} \mathrm{input}[..., a, b]

    The padded layout (the one ``cv2.integral`` uses) makes every box lookup branch-free: the sum
    over rows ``[y0, y1)`` and columns ``[x0, x1)`` is ``S[y1, x1] - S[y0, x1] - S[y1, x0] + S[y0, x0]``,
    and ``S`` is the exact integral of the piecewise-constant image at integer corners (its
    bilinear interpolation is the exact integral at real corners). Non-finite inputs propagate as
    in any running sum: a NaN or Inf pixel makes every entry below and to the right of it
    non-finite (``box_filter`` keeps them local; see its documentation).

    Args:
        input: tensor ``(..., H, W)``, any strides. float32/float64 give the same dtype,
            float16/bfloat16 are accumulated and returned in float32, integers and bool give exact
            int64 (wrapping on int64 overflow, as ``torch.cumsum``).
        dtype: a wider output dtype (``torch.float64`` for float32 or integer input), or None.
        algorithm: ``"auto"`` (a work-efficient, cache-blocked SIMD scan; bitwise identical for any
            thread count) or ``"doubling"`` (the paper's recursive doubling: log2(W) passes along
            rows then log2(H) along columns, each adding the value a doubling stride away).

    Returns:
        The table, differentiable to any order with respect to floating ``input``.

    Shape:
        - input: :math:`(*, H, W)`
        - output: :math:`(*, H + 1, W + 1)`

    Example:
        >>> x = torch.arange(6.0).reshape(2, 3)
        >>> sat(x)
        tensor([[ 0.,  0.,  0.,  0.],
                [ 0.,  0.,  1.,  3.],
                [ 0.,  3.,  8., 15.]])
        >>> sat(x, algorithm="doubling").equal(sat(x))
        True
    """
    return _lib.sat(input, dtype, algorithm)
