"""The device-generic twins ``torchsat::_<op>_generic``: fake kernels and autograd."""

from __future__ import annotations

import functools

import torch

from torchsat.ops._common import _GENERIC
from torchsat.ops.box_filter import (
    _box_filter_backward_fake,
    _box_filter_backward_formula,
    _box_filter_bwd_backward,
    _box_filter_bwd_setup_context,
    _box_filter_fake,
    _box_filter_setup_context,
    _box_filter_with_derivs_backward,
    _box_filter_with_derivs_fake,
    _box_filter_with_derivs_setup_context,
)
from torchsat.ops.box_sample import (
    _box_sample_backward_fake,
    _box_sample_backward_formula,
    _box_sample_bwd_backward,
    _box_sample_bwd_setup_context,
    _box_sample_fake,
    _box_sample_setup_context,
)
from torchsat.ops.glossy import (
    _glossy_backward_formula,
    _glossy_bwd_backward,
    _glossy_bwd_setup_context,
    _glossy_lookup_backward_fake,
    _glossy_lookup_fake,
    _glossy_setup_context,
)

# torchsat::_<op>_generic: the ATen-op implementations that serve the public ops on CUDA, MPS and
# XPU (csrc/ops/generic/), registered for every device under their own names with the public ops'
# schemas, fake kernels and autograd formulas (whose backward calls the generic backward ops), so
# that the tests run them on the CPU against the native kernels.
_GENERIC_TWINS = {
    "box_sample": (_box_sample_fake, _box_sample_backward_formula, _box_sample_setup_context),
    "_box_sample_backward": (_box_sample_backward_fake, _box_sample_bwd_backward, _box_sample_bwd_setup_context),
    "box_filter": (_box_filter_fake, _box_filter_backward_formula, _box_filter_setup_context),
    "_box_filter_with_derivs": (
        _box_filter_with_derivs_fake,
        _box_filter_with_derivs_backward,
        _box_filter_with_derivs_setup_context,
    ),
    "_box_filter_backward": (_box_filter_backward_fake, _box_filter_bwd_backward, _box_filter_bwd_setup_context),
    "_glossy_lookup": (_glossy_lookup_fake, _glossy_backward_formula, _glossy_setup_context),
    "_glossy_lookup_backward": (_glossy_lookup_backward_fake, _glossy_bwd_backward, _glossy_bwd_setup_context),
}


def generic_name(op: str) -> str:
    """The name of the device-generic twin of the operator ``torchsat::<op>``.

    Args:
        op: an operator name, with or without its leading underscore.

    Returns:
        ``_<op>_generic``, the name under ``torch.ops.torchsat``.

    Example:
        >>> generic_name("box_filter"), generic_name("_sat_backward")
        ('_box_filter_generic', '_sat_backward_generic')
    """
    return f"_{op.lstrip('_')}_generic"


for _op, (_fake, _backward, _setup) in _GENERIC_TWINS.items():
    torch.library.register_fake(f"torchsat::{generic_name(_op)}")(_fake)
    torch.library.register_autograd(
        f"torchsat::{generic_name(_op)}", functools.partial(_backward, ops=_GENERIC), setup_context=_setup
    )
