"""Fake kernels and autograd formulas of the ``torch.ops.torchsat`` operators.

The schemas and CPU kernels are registered in C++ (``csrc/``). Here every operator, backward
operators included, gets a fake (meta) kernel whose checks mirror the C++ ``TORCH_CHECK``
messages, and the differentiable ones get an autograd formula whose backward calls only
registered operators, so that double backward, ``torch.compile`` and ``torch.export`` work.
"""


from __future__ import annotations

# importing the modules registers the fake kernels and autograd formulas of the operators
from torchsat.ops import _common, box_conv, box_filter, box_sample, generic, glossy, guided, sat  # noqa: F401
from torchsat.ops._common import ALGORITHMS, BORDER_ALIASES, BORDERS, _check_border, sat_result_dtype  # noqa: F401
from torchsat.ops.generic import generic_name  # noqa: F401

__all__ = ["ALGORITHMS", "BORDERS", "BORDER_ALIASES", "sat_result_dtype", "generic_name"]
