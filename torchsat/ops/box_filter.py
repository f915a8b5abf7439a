"""Fake kernels and autograd of ``box_filter``, ``_box_filter_with_derivs`` and ``_box_filter_backward``."""

from __future__ import annotations

import torch
from torch import Tensor

from torchsat import _checks, _func
from torchsat._func import (
    add,
    batch_broadcast_right,
    batch_first,
    batch_padded,
    logical_shape,
    masked,
    save,
    zeros_for_none,
)
from torchsat.ops._common import _NATIVE, _check_border, _check_image_dims, _expandable, _lib, _nonempty, _OpSet


def _check_filter_args(input: Tensor, radius_y: Tensor, radius_x: Tensor, fn: str) -> None:
    _check_image_dims(input, fn)
    if not input.dtype.is_floating_point:
        raise RuntimeError(
            f"{fn}(): expected input of a floating dtype (float16, bfloat16, float32, float64), but got {input.dtype}"
        )
    for r, name in ((radius_y, "radius_y"), (radius_x, "radius_x")):
        _checks.same_device(r, name, input, "input", fn)
        if not _expandable(r.shape, input.shape):
            raise RuntimeError(
                f"{fn}(): expected {name} broadcastable to the input shape {list(input.shape)}, but got shape "
                f"{list(r.shape)}"
            )
        _checks.floating(r, name, fn)


@torch.library.register_fake("torchsat::box_filter")
def _box_filter_fake(input, radius_y, radius_x, border="normalize", table_dtype=None, offset=None):
    _check_border(border, "box_filter")
    _check_filter_args(input, radius_y, radius_x, "box_filter")
    if offset is not None:
        _checks.same_device(offset, "offset", input, "input", "box_filter")
        osz = [*input.shape[:-2], 1, 1]
        if not _expandable(offset.shape, osz):
            raise RuntimeError(
                f"box_filter(): expected offset broadcastable to input.shape[:-2] + (1, 1) = {osz}, but got shape "
                f"{list(offset.shape)}"
            )
    if table_dtype not in (None, torch.float32, torch.float64):
        raise RuntimeError(
            f"box_filter(): expected table_dtype None, torch.float32 or torch.float64, but got {table_dtype}"
        )
    return torch.empty(input.shape, dtype=input.dtype, device=input.device, memory_format=_func.memory_format(input))


@torch.library.register_fake("torchsat::_box_filter_with_derivs")
def _box_filter_with_derivs_fake(input, radius_y, radius_x=None, border="normalize"):
    _check_border(border, "_box_filter_with_derivs")
    _check_filter_args(input, radius_y, radius_y if radius_x is None else radius_x, "_box_filter_with_derivs")
    ddt = torch.float64 if input.dtype == torch.float64 else torch.float32
    fmt = _func.memory_format(input)
    out = torch.empty(input.shape, dtype=input.dtype, device=input.device, memory_format=fmt)
    deriv_y = torch.empty(input.shape, dtype=ddt, device=input.device, memory_format=fmt)
    deriv_x = (
        torch.empty((0,), dtype=ddt, device=input.device)
        if radius_x is None
        else torch.empty(input.shape, dtype=ddt, device=input.device, memory_format=fmt)
    )
    return out, deriv_y, deriv_x


@torch.library.register_fake("torchsat::_box_filter_backward")
def _box_filter_backward_fake(grad, input, radius_y, radius_x, border, output_mask, deriv_y=None, deriv_x=None):
    _check_border(border, "_box_filter_backward")
    if deriv_x is not None and deriv_y is None:
        raise RuntimeError("_box_filter_backward(): expected deriv_y with deriv_x")
    if deriv_y is not None and output_mask[2] and deriv_x is None:
        raise RuntimeError("_box_filter_backward(): expected deriv_x for the radius_x gradient")
    for d, name in ((deriv_y, "deriv_y"), (deriv_x, "deriv_x")):
        if d is not None and d.shape != grad.shape:
            raise RuntimeError(
                f"_box_filter_backward(): expected {name} of the grad shape {list(grad.shape)}, but got shape "
                f"{list(d.shape)}"
            )
    if (output_mask[1] or output_mask[2]) and input is None and deriv_y is None:
        raise RuntimeError("_box_filter_backward(): input is required for the radius gradients")
    _check_filter_args(input if input is not None else grad, radius_y, radius_x, "_box_filter_backward")
    # the image gradient has the output gradient's layout
    g_input = (
        torch.empty(grad.shape, dtype=grad.dtype, device=grad.device, memory_format=_func.memory_format(grad))
        if output_mask[0]
        else grad.new_empty((0,))
    )
    # radius gradients come summed to the radii's own shapes
    g_ry = (
        grad.new_empty(radius_y.shape, dtype=radius_y.dtype)
        if output_mask[1]
        else grad.new_empty((0,), dtype=radius_y.dtype)
    )
    g_rx = (
        grad.new_empty(radius_x.shape, dtype=radius_x.dtype)
        if output_mask[2]
        else grad.new_empty((0,), dtype=radius_x.dtype)
    )
    return g_input, g_ry, g_rx


def _box_filter_setup_context(ctx, inputs, output) -> None:
    input, radius_y, radius_x, border, _table_dtype, _offset = inputs
    needs_r = ctx.needs_input_grad[1] or ctx.needs_input_grad[2]
    # The image gradient needs only the radii (and keeps the image's layout); the input is kept
    # only for radius gradients.
    channels_last = _func.is_channels_last(input)
    save(ctx, input if needs_r else None, radius_y, radius_x, border=border, channels_last=channels_last)


def _box_filter_backward_formula(ctx, grad: Tensor | None, *, ops: _OpSet | None = None):
    ops = ops or _NATIVE
    input, radius_y, radius_x = ctx.saved_tensors
    mask = list(ctx.needs_input_grad[:3])
    if grad is None or not any(mask):
        return None, None, None, None, None, None
    # the radius gradients come back in the radii's own shapes; the image gradient in the layout of
    # the output gradient, made the image's
    grad = _func.to_channels_last(grad, ctx.channels_last and mask[0])
    g_in, g_ry, g_rx = ops.box_filter_backward(grad, input, radius_y, radius_x, ctx.border, mask)
    return (*masked((g_in, g_ry, g_rx), mask), None, None, None)


def _radius_tangent(derivs: tuple[Tensor, Tensor], t_ry: Tensor | None, t_rx: Tensor | None) -> Tensor | None:
    """The output tangent from the radius tangents: d(output)/d(radius) is per pixel (the radii broadcast)."""
    tangent = None
    for d, t in zip(derivs, (t_ry, t_rx)):
        if t is not None:
            tangent = add(tangent, d * t.to(d.dtype))
    return tangent


def _box_filter_jvp(ctx, inputs, output, t_input, t_ry, t_rx, *_):
    # linear in the image (an offset changes no value, only the rounding); the radius tangents use
    # the derivative cells the radius gradients are made of
    input, radius_y, radius_x, border, _table_dtype, _offset = inputs
    tangent = None if t_input is None else _lib.box_filter(t_input, radius_y, radius_x, border)
    if t_ry is not None or t_rx is not None:
        _, deriv_y, deriv_x = _lib._box_filter_with_derivs(input, radius_y, radius_x, border)
        tangent = add(tangent, _radius_tangent((deriv_y, deriv_x), t_ry, t_rx))
    return tangent.to(output.dtype)


def _same_radius(radius_y: Tensor, radius_x: Tensor, in_dims) -> bool:
    """Whether the two radii are one tensor (the operators check and convert it once)."""
    return radius_y is radius_x and in_dims[0] == in_dims[1]


def _box_filter_vmap(info, in_dims, input, radius_y, radius_x, border, table_dtype, offset):
    x, ry, rx, off = batch_broadcast_right(
        info.batch_size, in_dims[:3] + in_dims[5:], input, radius_y, radius_x, offset
    )
    if _same_radius(radius_y, radius_x, in_dims[1:3]):
        rx = ry
    return _lib.box_filter(x, ry, rx, border, table_dtype, off), 0


_func.register_autograd(
    "torchsat::box_filter",
    _box_filter_backward_formula,
    setup_context=_box_filter_setup_context,
    jvp=_box_filter_jvp,
    vmap=_box_filter_vmap,
)


def _box_filter_with_derivs_setup_context(ctx, inputs, output) -> None:
    input, radius_y, radius_x, border = inputs
    _out, deriv_y, deriv_x = output
    iso = radius_x is None
    ctx.mark_non_differentiable(deriv_y, deriv_x)
    # The radius gradients are grad * deriv, with no second pass over a table. The input is only
    # passed on so that a double backward through them reaches the backward op's clear error.
    save(
        ctx,
        input,
        radius_y,
        radius_x,
        deriv_y,
        None if iso else deriv_x,
        border=border,
        iso=iso,
        channels_last=_func.is_channels_last(input),
    )


def _box_filter_with_derivs_backward(ctx, grad: Tensor | None, _g_dy, _g_dx, *, ops: _OpSet | None = None):
    ops = ops or _NATIVE
    input, radius_y, radius_x, deriv_y, deriv_x = ctx.saved_tensors
    mask = list(ctx.needs_input_grad[:3])
    if ctx.iso:
        radius_x, mask[2] = radius_y, False
    if grad is None or not any(mask):
        return None, None, None, None
    grad = _func.to_channels_last(grad, ctx.channels_last)  # the image gradient takes grad's layout
    g_in, g_ry, g_rx = ops.box_filter_backward(
        grad, input, radius_y, radius_x, ctx.border, mask, deriv_y=deriv_y, deriv_x=deriv_x
    )
    return (*masked((g_in, g_ry, g_rx), mask), None)


def _box_filter_with_derivs_jvp(ctx, inputs, output, t_input, t_ry, t_rx, *_):
    input, radius_y, radius_x, border = inputs
    out, deriv_y, deriv_x = output
    tangent = (
        None
        if t_input is None
        else _lib.box_filter(t_input, radius_y, radius_y if radius_x is None else radius_x, border)
    )
    tangent = add(tangent, _radius_tangent((deriv_y, deriv_x), t_ry, t_rx))
    # the derivative maps are not differentiable
    return tangent.to(out.dtype), None, None


def _box_filter_with_derivs_vmap(info, in_dims, input, radius_y, radius_x, border):
    x, ry, rx = batch_broadcast_right(info.batch_size, in_dims[:3], input, radius_y, radius_x)
    out, deriv_y, deriv_x = _lib._box_filter_with_derivs(x, ry, rx, border)
    return (out, deriv_y, deriv_x), (0, 0, None if rx is None else 0)


_func.register_autograd(
    "torchsat::_box_filter_with_derivs",
    _box_filter_with_derivs_backward,
    setup_context=_box_filter_with_derivs_setup_context,
    jvp=_box_filter_with_derivs_jvp,
    vmap=_box_filter_with_derivs_vmap,
)


def _box_filter_bwd_setup_context(ctx, inputs, output) -> None:
    grad, input, radius_y, radius_x, border, mask, *_derivs = inputs
    save(ctx, grad, radius_y, radius_x, border=border)


def _box_filter_bwd_backward(ctx, gg_input, gg_ry, gg_rx, *, ops: _OpSet | None = None):
    # grad_input = L(r)^T grad: its derivative is box_filter(gg) for grad and the radius gradient
    # of box_filter(gg) paired with grad.
    ops = ops or _NATIVE
    grad, radius_y, radius_x = ctx.saved_tensors
    if _nonempty(gg_ry) or _nonempty(gg_rx):
        raise NotImplementedError(
            "box_filter: double backward through the radius gradients is not supported; only the image "
            "path is twice differentiable"
        )
    needs = ctx.needs_input_grad
    if gg_input is None or not (needs[0] or needs[2] or needs[3]):
        return None, None, None, None, None, None, None, None
    d_grad = ops.box_filter(gg_input, radius_y, radius_x, ctx.border) if needs[0] else None
    d_ry = d_rx = None
    if needs[2] or needs[3]:
        _, d_ry, d_rx = ops.box_filter_backward(
            grad, gg_input, radius_y, radius_x, ctx.border, [False, needs[2], needs[3]]
        )
        d_ry = d_ry if needs[2] else None
        d_rx = d_rx if needs[3] else None
    return d_grad, None, d_ry, d_rx, None, None, None, None


def _box_filter_bwd_jvp(ctx, inputs, output, t_grad, t_input, t_ry, t_rx, _tb, _tm, t_dy=None, t_dx=None):
    # grad_input = L(r)^T grad is linear in grad; the radius gradients are bilinear in (grad, input)
    grad, input, radius_y, radius_x, border, mask, deriv_y, deriv_x = inputs
    if t_ry is not None or t_rx is not None or t_dy is not None or t_dx is not None:
        raise NotImplementedError(
            "box_filter: forward-mode derivatives of the gradients with respect to the radius are not supported; "
            "only the image path is twice differentiable"
        )
    tangents = [None, None, None]
    if t_grad is not None:
        # with the derivative maps, the radius gradients are grad * deriv: linear in grad too
        tangents = list(_lib._box_filter_backward(t_grad, input, radius_y, radius_x, border, mask, deriv_y, deriv_x))
    if t_input is not None and (mask[1] or mask[2]):
        parts = _lib._box_filter_backward(grad, t_input, radius_y, radius_x, border, [False, *mask[1:]])
        tangents = [add(t, p) if m else t for t, p, m in zip(tangents, parts, [False, *mask[1:]])]
    return zeros_for_none(tangents, output)


def _box_filter_bwd_vmap(info, in_dims, grad, input, radius_y, radius_x, border, mask, deriv_y, deriv_x):
    # the radius gradients come back per sample: radii that get one get the batch dimension too
    b = info.batch_size
    image_like = [
        batch_first(x, d, b)
        for x, d in ((grad, in_dims[0]), (input, in_dims[1]), (deriv_y, in_dims[6]), (deriv_x, in_dims[7]))
    ]
    nd = image_like[0].dim() - 1
    ry, rx = (
        batch_padded(r, d, nd, expand=b if m else None)
        for r, d, m in ((radius_y, in_dims[2], mask[1]), (radius_x, in_dims[3], mask[2]))
    )
    if _same_radius(radius_y, radius_x, in_dims[2:4]):
        rx = ry
    g_in, g_ry, g_rx = _lib._box_filter_backward(image_like[0], image_like[1], ry, rx, border, mask, *image_like[2:])
    outs = (
        g_in,
        g_ry.reshape(b, *logical_shape(radius_y, in_dims[2])) if mask[1] else g_ry,
        g_rx.reshape(b, *logical_shape(radius_x, in_dims[3])) if mask[2] else g_rx,
    )
    return outs, tuple(0 if m else None for m in mask)


_func.register_autograd(
    "torchsat::_box_filter_backward",
    _box_filter_bwd_backward,
    setup_context=_box_filter_bwd_setup_context,
    jvp=_box_filter_bwd_jvp,
    vmap=_box_filter_bwd_vmap,
)
