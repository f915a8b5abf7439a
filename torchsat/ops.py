"""Fake kernels and autograd formulas of the ``torch.ops.torchsat`` operators.

The schemas and CPU kernels are registered in C++ (``csrc/``). Here every operator, backward
operators included, gets a fake (meta) kernel whose checks mirror the C++ ``TORCH_CHECK``
messages, and the differentiable ones get an autograd formula whose backward calls only
registered operators, so that double backward, ``torch.compile`` and ``torch.export`` work.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import torch
from torch import Tensor

from torchsat import _func
from torchsat._func import add, batch_first, batch_padded, batched_out, logical_shape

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
ALGORITHMS = ("auto", "doubling")
#: Border modes, named as PyTorch names them (see the README's border table).
BORDERS = ("zeros", "normalize", "replicate", "reflect", "symmetric", "circular")
#: Other accepted names: torchsat's earlier names of two modes (same meaning).
BORDER_ALIASES = {"zero": "zeros", "wrap": "circular"}


def sat_result_dtype(in_dtype: torch.dtype, dtype: torch.dtype | None) -> torch.dtype:
    """Output dtype of ``sat`` for an input dtype and an optional requested dtype (C++ mirror)."""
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
    if algorithm not in ALGORITHMS:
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


# ------------------------------------------------------------------------------- box_sample
def _expandable(shape, target) -> bool:
    """Whether ``shape`` expands to ``target`` (the C++ ``at::is_expandable_to``)."""
    return len(shape) <= len(target) and all(s in (1, t) for s, t in zip(reversed(shape), reversed(target)))


def _nonempty(t: Tensor | None) -> bool:
    return t is not None and t.numel() > 0


def _check_border(border: str, fn: str) -> str:
    """The canonical name of ``border`` (an alias resolved); the C++ ``parse_border`` rule and wording."""
    if border in BORDERS:
        return border
    if border in BORDER_ALIASES:
        return BORDER_ALIASES[border]
    raise RuntimeError(
        f"{fn}(): border must be one of 'zeros', 'normalize', 'replicate', 'reflect', 'symmetric', 'circular' "
        f"(or the aliases 'zero', 'wrap'), but got '{border}'"
    )


def _check_sample_args(table: Tensor, grid: Tensor, half_size: Tensor, fn: str) -> None:
    if table.dim() != 4:
        raise RuntimeError(f"{fn}(): expected table of shape (N, C, H+1, W+1), but got shape {list(table.shape)}")
    if table.dtype not in (torch.float32, torch.float64):
        raise RuntimeError(
            f"{fn}(): expected table of dtype torch.float32 or torch.float64, but got {table.dtype} "
            "(build it with torchsat.sat(x, dtype=torch.float64))"
        )
    if grid.dim() != 4 or grid.shape[3] != 2:
        raise RuntimeError(f"{fn}(): expected grid of shape (N, Ho, Wo, 2), but got shape {list(grid.shape)}")
    if grid.dtype not in (torch.float32, torch.float64):
        raise RuntimeError(f"{fn}(): expected grid of dtype torch.float32 or torch.float64, but got {grid.dtype}")
    if half_size.dtype != grid.dtype:
        raise RuntimeError(
            f"{fn}(): expected half_size of dtype {grid.dtype} (the dtype of grid), but got {half_size.dtype}"
        )
    if grid.shape[0] != table.shape[0]:
        raise RuntimeError(
            f"{fn}(): expected grid batch size {table.shape[0]} (the batch size of table), but got {grid.shape[0]}"
        )
    if not (table.device == grid.device == half_size.device):
        raise RuntimeError(
            f"{fn}(): expected table, grid and half_size on the same device, but got {table.device}, "
            f"{grid.device} and {half_size.device}"
        )
    if table.shape[2] < 1 or table.shape[3] < 1:
        raise RuntimeError(
            f"{fn}(): expected table of shape (N, C, H+1, W+1) with H+1 >= 1 and W+1 >= 1, but got shape "
            f"{list(table.shape)}"
        )
    full = [grid.shape[0], grid.shape[1], grid.shape[2], 2]
    if not _expandable(half_size.shape, full):
        raise RuntimeError(
            f"{fn}(): expected half_size broadcastable to (N, Ho, Wo, 2) = {full}, but got shape "
            f"{list(half_size.shape)}"
        )


@torch.library.register_fake("torchsat::box_sample")
def _box_sample_fake(table: Tensor, grid: Tensor, half_size: Tensor, border: str = "zeros") -> Tensor:
    _check_border(border, "box_sample")
    _check_sample_args(table, grid, half_size, "box_sample")
    return table.new_empty((table.shape[0], table.shape[1], grid.shape[1], grid.shape[2]))


@torch.library.register_fake("torchsat::_box_sample_backward")
def _box_sample_backward_fake(grad, table, grid, half_size, border, output_mask):
    _check_border(border, "_box_sample_backward")
    _check_sample_args(table, grid, half_size, "_box_sample_backward")
    n, ho, wo = grid.shape[0], grid.shape[1], grid.shape[2]
    g_table = table.new_empty(table.shape) if output_mask[0] else table.new_empty((0,))
    g_grid = grid.new_empty((n, ho, wo, 2)) if output_mask[1] else grid.new_empty((0,))
    g_half = grid.new_empty((n, ho, wo, 2)) if output_mask[2] else grid.new_empty((0,))
    return g_table, g_grid, g_half


def _box_sample_setup_context(ctx, inputs, output) -> None:
    table, grid, half_size, border = inputs
    ctx.border = border
    ctx.half_shape = half_size.shape
    ctx.save_for_backward(table, grid, half_size)
    ctx.set_materialize_grads(False)


def _box_sample_backward_formula(ctx, grad: Tensor | None, *, ops: _OpSet | None = None):
    ops = ops or _NATIVE
    table, grid, half_size = ctx.saved_tensors
    mask = list(ctx.needs_input_grad[:3])
    if grad is None or not any(mask):
        return None, None, None, None
    g_table, g_grid, g_half = ops.box_sample_backward(grad, table, grid, half_size, ctx.border, mask)
    return (
        g_table if mask[0] else None,
        g_grid if mask[1] else None,
        g_half.sum_to_size(ctx.half_shape) if mask[2] else None,
        None,
    )


def _per_channel_sample_derivs(table: Tensor, grid: Tensor, half_size: Tensor, border: str, mask):
    """d(output[n, c])/d(grid) and d(output[n, c])/d(half_size), each ``(N, C, Ho, Wo, 2)``.

    The backward operator sums them over the channels; with the channels folded into the batch
    (and a gradient of ones) it returns them one by one: the same derivative cells the backward
    reads.
    """
    n, c = table.shape[:2]
    ho, wo = grid.shape[1:3]
    fold = (n * c, ho, wo, 2)
    grid_c = grid.unsqueeze(1).expand(n, c, ho, wo, 2).reshape(fold)
    half_c = torch.broadcast_to(half_size, (n, ho, wo, 2)).unsqueeze(1).expand(n, c, ho, wo, 2).reshape(fold)
    ones = table.new_ones((n * c, 1, ho, wo))
    _, d_grid, d_half = _lib._box_sample_backward(
        ones, table.reshape(n * c, 1, *table.shape[2:]), grid_c, half_c, border, [False, *mask]
    )
    unfold = (n, c, ho, wo, 2)
    return d_grid.reshape(unfold) if mask[0] else None, d_half.reshape(unfold) if mask[1] else None


def _box_sample_jvp(ctx, inputs, output, t_table, t_grid, t_half, _t_border=None):
    table, grid, half_size, border = inputs
    tangent = None if t_table is None else _lib.box_sample(t_table, grid, half_size, border)
    if t_grid is not None or t_half is not None:
        d_grid, d_half = _per_channel_sample_derivs(
            table, grid, half_size, border, [t_grid is not None, t_half is not None]
        )
        for d, t in ((d_grid, t_grid), (d_half, t_half)):
            if d is not None:
                tangent = add(tangent, (d * t.unsqueeze(1).to(d.dtype)).sum(-1))
    return tangent.to(output.dtype)


def _sample_batch(x: Tensor, bdim: int | None, size: int, n: int) -> Tensor:
    """A ``(N, Ho, Wo, 2)``-broadcastable ``half_size`` as a full ``(B, N, ...)`` tensor (a view)."""
    x = batch_padded(x, bdim, 4)
    return x.expand(size, n, *x.shape[2:])


def _box_sample_vmap(info, in_dims, table, grid, half_size, border):
    b = info.batch_size
    t_dim, g_dim, h_dim = in_dims[:3]
    n = table.shape[0 if t_dim is None else 1]
    grid = batch_first(grid, g_dim, b)
    half = _sample_batch(half_size, h_dim, b, n)
    if t_dim is None:
        # one table, many grids: fold the batch into the output rows (the table is not copied)
        ho, wo = grid.shape[2:4]
        fold_rows = lambda x: x.expand(b, n, ho, wo, 2).movedim(0, 1).reshape(n, b * ho, wo, 2)  # noqa: E731
        out = _lib.box_sample(table, fold_rows(grid), fold_rows(half), border)
        return out.reshape(n, out.shape[1], b, ho, wo), 2
    table = table.movedim(t_dim, 0)
    fold = lambda x: x.reshape(b * n, *x.shape[2:])  # noqa: E731
    out = _lib.box_sample(fold(table), fold(grid), fold(half.expand(b, n, *grid.shape[2:4], 2)), border)
    return batched_out(out, b)


_func.register_autograd(
    "torchsat::box_sample",
    _box_sample_backward_formula,
    setup_context=_box_sample_setup_context,
    jvp=_box_sample_jvp,
    vmap=_box_sample_vmap,
)


def _box_sample_bwd_setup_context(ctx, inputs, output) -> None:
    grad, table, grid, half_size, border, mask = inputs
    ctx.border = border
    ctx.mask = mask
    ctx.half_shape = half_size.shape
    ctx.save_for_backward(grad, table, grid, half_size)
    ctx.set_materialize_grads(False)


def _box_sample_bwd_backward(ctx, gg_table, gg_grid, gg_half, *, ops: _OpSet | None = None):
    # grad_table = L(grid, half)^T grad is linear in grad: <gg, L^T grad> = <L gg, grad>, so its
    # derivative is box_sample(gg, ...) for grad and the grid/half gradient of that lookup.
    ops = ops or _NATIVE
    grad, table, grid, half_size = ctx.saved_tensors
    # Outputs masked out by output_mask are empty; their (zero) cotangents carry nothing.
    if _nonempty(gg_grid) or _nonempty(gg_half):
        raise NotImplementedError(
            "box_sample: double backward through the grid or half_size gradients is not supported; "
            "only the table path is twice differentiable"
        )
    needs = ctx.needs_input_grad
    if gg_table is None or not (needs[0] or needs[2] or needs[3]):
        return None, None, None, None, None, None
    d_grad = ops.box_sample(gg_table, grid, half_size, ctx.border) if needs[0] else None
    d_grid = d_half = None
    if needs[2] or needs[3]:
        _, d_grid, d_half = ops.box_sample_backward(
            grad, gg_table, grid, half_size, ctx.border, [False, needs[2], needs[3]]
        )
        d_grid = d_grid if needs[2] else None
        d_half = d_half.sum_to_size(ctx.half_shape) if needs[3] else None
    return d_grad, None, d_grid, d_half, None, None


def _box_sample_bwd_jvp(ctx, inputs, output, t_grad, t_table, t_grid, t_half, *_):
    # grad_table is linear in grad; grad_grid and grad_half are bilinear in (grad, table)
    grad, table, grid, half_size, border, mask = inputs
    if t_grid is not None or t_half is not None:
        raise NotImplementedError(
            "box_sample: forward-mode derivatives of the gradients with respect to grid or half_size are not "
            "supported; only the table path is twice differentiable"
        )
    tangents = [None, None, None]
    for g, tab in ((t_grad, table), (grad, t_table)):
        if g is None or tab is None:
            continue
        parts = _lib._box_sample_backward(g, tab, grid, half_size, border, [mask[0] and tab is table, *mask[1:]])
        tangents = [add(t, p) if m else t for t, p, m in zip(tangents, parts, [mask[0] and tab is table, *mask[1:]])]
    return tuple(t if t is not None else torch.zeros_like(o) for t, o in zip(tangents, output))


def _box_sample_bwd_vmap(info, in_dims, grad, table, grid, half_size, border, mask):
    # every gradient comes back per sample: fold the batch into N, expanding what is not batched
    b = info.batch_size
    grad, table, grid = (batch_first(x, d, b) for x, d in zip((grad, table, grid), in_dims))
    n = table.shape[1]
    half = _sample_batch(half_size, in_dims[3], b, n).expand(b, n, *grid.shape[2:4], 2)
    fold = lambda x: x.reshape(b * n, *x.shape[2:])  # noqa: E731
    outs = _lib._box_sample_backward(fold(grad), fold(table), fold(grid), fold(half), border, mask)
    outs, dims = zip(*(batched_out(o, b) for o in outs))
    return tuple(outs), tuple(dims)


_func.register_autograd(
    "torchsat::_box_sample_backward",
    _box_sample_bwd_backward,
    setup_context=_box_sample_bwd_setup_context,
    jvp=_box_sample_bwd_jvp,
    vmap=_box_sample_bwd_vmap,
)


# ------------------------------------------------------------------------------- box_filter
def _check_filter_args(input: Tensor, radius_y: Tensor, radius_x: Tensor, fn: str) -> None:
    if input.dim() < 2:
        raise RuntimeError(
            f"{fn}(): expected input with at least 2 dimensions (..., H, W), but got {input.dim()} "
            f"dimension(s) with shape {list(input.shape)}"
        )
    if not input.dtype.is_floating_point:
        raise RuntimeError(
            f"{fn}(): expected input of a floating dtype (float16, bfloat16, float32, float64), but got {input.dtype}"
        )
    for r, name in ((radius_y, "radius_y"), (radius_x, "radius_x")):
        if r.device != input.device:
            raise RuntimeError(f"{fn}(): expected {name} on the device of input ({input.device}), but got {r.device}")
        if not _expandable(r.shape, input.shape):
            raise RuntimeError(
                f"{fn}(): expected {name} broadcastable to the input shape {list(input.shape)}, but got shape "
                f"{list(r.shape)}"
            )
        if not r.dtype.is_floating_point:
            raise RuntimeError(f"{fn}(): expected {name} to be a floating tensor, but got {r.dtype}")


@torch.library.register_fake("torchsat::box_filter")
def _box_filter_fake(input, radius_y, radius_x, border="normalize", table_dtype=None, offset=None):
    _check_border(border, "box_filter")
    _check_filter_args(input, radius_y, radius_x, "box_filter")
    if offset is not None:
        if offset.device != input.device:
            raise RuntimeError(
                f"box_filter(): expected offset on the device of input ({input.device}), but got {offset.device}"
            )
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
    return torch.empty(input.shape, dtype=input.dtype, device=input.device)


@torch.library.register_fake("torchsat::_box_filter_with_derivs")
def _box_filter_with_derivs_fake(input, radius_y, radius_x=None, border="normalize"):
    _check_border(border, "_box_filter_with_derivs")
    _check_filter_args(input, radius_y, radius_y if radius_x is None else radius_x, "_box_filter_with_derivs")
    ddt = torch.float64 if input.dtype == torch.float64 else torch.float32
    out = torch.empty(input.shape, dtype=input.dtype, device=input.device)
    deriv_y = torch.empty(input.shape, dtype=ddt, device=input.device)
    deriv_x = torch.empty((0,) if radius_x is None else input.shape, dtype=ddt, device=input.device)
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
    g_input = torch.empty(grad.shape, dtype=grad.dtype, device=grad.device) if output_mask[0] else grad.new_empty((0,))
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
    ctx.border = border
    ctx.channels_last = _func.is_channels_last(input)  # the image gradient keeps the image's layout
    needs_r = ctx.needs_input_grad[1] or ctx.needs_input_grad[2]
    # The image gradient needs only the radii; the input is kept only for radius gradients.
    ctx.save_for_backward(input if needs_r else None, radius_y, radius_x)
    ctx.set_materialize_grads(False)


def _box_filter_backward_formula(ctx, grad: Tensor | None, *, ops: _OpSet | None = None):
    ops = ops or _NATIVE
    input, radius_y, radius_x = ctx.saved_tensors
    mask = list(ctx.needs_input_grad[:3])
    if grad is None or not any(mask):
        return None, None, None, None, None, None
    # the radius gradients come back in the radii's own shapes
    g_in, g_ry, g_rx = ops.box_filter_backward(grad, input, radius_y, radius_x, ctx.border, mask)
    return (
        _func.to_channels_last(g_in, ctx.channels_last) if mask[0] else None,
        g_ry if mask[1] else None,
        g_rx if mask[2] else None,
        None,
        None,
        None,
    )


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


def _filter_batch(info, in_dims, input, *per_pixel):
    """Fold the vmapped dimension into the leading dimensions of an image and its broadcastable arguments."""
    x = batch_first(input, in_dims[0], info.batch_size)
    nd = x.dim() - 1
    return x, *(batch_padded(a, d, nd) for a, d in zip(per_pixel, in_dims[1:]))


def _same_radius(radius_y: Tensor, radius_x: Tensor, in_dims) -> bool:
    """Whether the two radii are one tensor (the operators check and convert it once)."""
    return radius_y is radius_x and in_dims[0] == in_dims[1]


def _box_filter_vmap(info, in_dims, input, radius_y, radius_x, border, table_dtype, offset):
    x, ry, rx, off = _filter_batch(info, in_dims[:3] + in_dims[5:], input, radius_y, radius_x, offset)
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
    ctx.border = border
    ctx.iso = radius_x is None
    ctx.channels_last = _func.is_channels_last(input)
    ctx.mark_non_differentiable(deriv_y, deriv_x)
    # The radius gradients are grad * deriv, with no second pass over a table. The input is only
    # passed on so that a double backward through them reaches the backward op's clear error.
    ctx.save_for_backward(input, radius_y, radius_x, deriv_y, None if ctx.iso else deriv_x)
    ctx.set_materialize_grads(False)


def _box_filter_with_derivs_backward(ctx, grad: Tensor | None, _g_dy, _g_dx, *, ops: _OpSet | None = None):
    ops = ops or _NATIVE
    input, radius_y, radius_x, deriv_y, deriv_x = ctx.saved_tensors
    mask = list(ctx.needs_input_grad[:3])
    if ctx.iso:
        radius_x, mask[2] = radius_y, False
    if grad is None or not any(mask):
        return None, None, None, None
    g_in, g_ry, g_rx = ops.box_filter_backward(
        grad, input, radius_y, radius_x, ctx.border, mask, deriv_y=deriv_y, deriv_x=deriv_x
    )
    g_in = _func.to_channels_last(g_in, ctx.channels_last)
    return (g_in if mask[0] else None, g_ry if mask[1] else None, g_rx if mask[2] else None, None)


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
    x, ry, rx = _filter_batch(info, in_dims[:3], input, radius_y, radius_x)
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
    ctx.border = border
    ctx.save_for_backward(grad, radius_y, radius_x)
    ctx.set_materialize_grads(False)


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
    return tuple(t if t is not None else torch.zeros_like(o) for t, o in zip(tangents, output))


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


# ---------------------------------------------------------------------------- _glossy_lookup
def _check_glossy_args(faces, solid_angle, directions, exponent, widths, weights, fn: str) -> None:
    if faces.dim() != 5 or faces.shape[1] != 2 or min(faces.shape[2:]) < 1 or faces.shape[3] != faces.shape[4]:
        raise RuntimeError(
            f"{fn}(): expected faces of shape (N, 2, C, S, S) with C >= 1 and S >= 1, but got shape {list(faces.shape)}"
        )
    if faces.dtype not in (torch.float32, torch.float64):
        raise RuntimeError(f"{fn}(): expected faces of dtype torch.float32 or torch.float64, but got {faces.dtype}")
    s = faces.shape[3]
    if list(solid_angle.shape) != [s, s] or solid_angle.dtype != torch.float64:
        raise RuntimeError(
            f"{fn}(): expected solid_angle of shape (S, S) = ({s}, {s}) and dtype torch.float64, but got "
            f"{list(solid_angle.shape)} {solid_angle.dtype}"
        )
    if directions.dim() != 3 or directions.shape[2] != 3 or directions.shape[0] != faces.shape[0]:
        raise RuntimeError(
            f"{fn}(): expected directions of shape (N, P, 3) with N = {faces.shape[0]} (the batch size of faces), "
            f"but got shape {list(directions.shape)}"
        )
    if directions.dtype not in (torch.float32, torch.float64):
        raise RuntimeError(
            f"{fn}(): expected directions of dtype torch.float32 or torch.float64, but got {directions.dtype}"
        )
    if exponent.dtype != directions.dtype:
        raise RuntimeError(
            f"{fn}(): expected exponent of dtype {directions.dtype} (the dtype of directions), but got {exponent.dtype}"
        )
    if exponent.dim() != 2 or list(exponent.shape) != list(directions.shape[:2]):
        raise RuntimeError(
            f"{fn}(): expected exponent of shape (N, P) = ({directions.shape[0]}, {directions.shape[1]}), but got "
            f"shape {list(exponent.shape)}"
        )
    if not (faces.device == solid_angle.device == directions.device == exponent.device):
        raise RuntimeError(
            f"{fn}(): expected faces, solid_angle, directions and exponent on the same device, but got "
            f"{faces.device}, {solid_angle.device}, {directions.device} and {exponent.device}"
        )
    if not 1 <= len(widths) <= 3 or len(weights) != len(widths):
        raise RuntimeError(
            f"{fn}(): expected 1 to 3 widths and as many weights, but got {len(widths)} widths and "
            f"{len(weights)} weights"
        )


def _glossy_table_shape(faces: Tensor) -> tuple[int, ...]:
    n, _, c, s, _ = faces.shape
    group = 4 if c + 1 <= 4 else 8
    return (n, 2, s + 1, s + 1, -(-(c + 1) // group) * group)


def _check_glossy_view(view, directions: Tensor, fn: str) -> None:
    if view is None:
        return
    n, p = directions.shape[:2]
    if view.dim() != 3 or view.shape[0] != n or view.shape[2] != 3 or view.shape[1] not in (1, p):
        raise RuntimeError(
            f"{fn}(): expected view of shape (N, 1, 3) or (N, P, 3) = ({n}, {p}, 3), but got shape {list(view.shape)}"
        )
    if view.dtype != directions.dtype:
        raise RuntimeError(
            f"{fn}(): expected view of dtype {directions.dtype} (the dtype of directions), but got {view.dtype}"
        )
    if view.device != directions.device:
        raise RuntimeError(
            f"{fn}(): expected view on the device of directions ({directions.device}), but got {view.device}"
        )


# scalars: extent, seam_band, min_box_texels, max_half_angle, min_den, widths, weights
@torch.library.register_fake("torchsat::_glossy_lookup")
def _glossy_lookup_fake(faces, solid_angle, directions, exponent, *scalars, view=None):
    if len(scalars) == 8:  # view given positionally
        *scalars, view = scalars
    _check_glossy_args(faces, solid_angle, directions, exponent, scalars[5], scalars[6], "_glossy_lookup")
    _check_glossy_view(view, directions, "_glossy_lookup")
    n, p = directions.shape[:2]
    out = faces.new_empty((n, faces.shape[2], p))
    return out, faces.new_empty(_glossy_table_shape(faces), dtype=torch.float64)


@torch.library.register_fake("torchsat::_glossy_lookup_backward")
def _glossy_lookup_backward_fake(grad, faces, table, solid_angle, directions, exponent, *rest):
    *scalars, view, output_mask = rest
    fn = "_glossy_lookup_backward"
    _check_glossy_args(faces, solid_angle, directions, exponent, scalars[5], scalars[6], fn)
    _check_glossy_view(view, directions, fn)
    return (
        torch.empty_like(faces) if output_mask[0] else faces.new_empty((0,)),
        torch.empty_like(directions) if output_mask[1] else directions.new_empty((0,)),
        torch.empty_like(exponent) if output_mask[2] else exponent.new_empty((0,)),
    )


def _glossy_setup_context(ctx, inputs, output) -> None:
    faces, solid_angle, directions, exponent, *scalars = inputs
    view = scalars.pop() if len(scalars) == 8 else None  # view given (it may be omitted)
    ctx.scalars = scalars
    ctx.mark_non_differentiable(output[1])
    ctx.save_for_backward(faces, output[1], solid_angle, directions, exponent, view)
    ctx.set_materialize_grads(False)


def _glossy_backward_formula(ctx, grad: Tensor | None, _grad_table: Tensor | None, *, ops: _OpSet | None = None):
    ops = ops or _NATIVE
    faces, table, solid_angle, directions, exponent, view = ctx.saved_tensors
    needs = ctx.needs_input_grad
    if len(needs) > 11 and needs[11]:
        raise NotImplementedError(
            "_glossy_lookup: there is no gradient for view; reflect the view directions with envmap.reflect and "
            "look up the reflected directions instead"
        )
    mask = [needs[0], needs[2], needs[3]]
    if grad is None or not any(mask):
        return (None,) * len(needs)
    g_faces, g_dir, g_exp = ops.glossy_lookup_backward(
        grad, faces, table, solid_angle, directions, exponent, *ctx.scalars, view, mask
    )
    grads = (g_faces if mask[0] else None, None, g_dir if mask[1] else None, g_exp if mask[2] else None)
    return grads + (None,) * (len(needs) - 4)


def _glossy_jvp(ctx, inputs, output, t_faces, _t_solid, t_dir, t_exp, *rest):
    # linear in the faces (a ratio of box sums whose denominator depends on the box only); the
    # direction and exponent tangents use the backward operator's derivatives, one channel at a time
    faces, solid_angle, directions, exponent, *scalars = inputs
    *scalars, view = scalars
    if rest and rest[-1] is not None:
        raise NotImplementedError(
            "_glossy_lookup: there is no derivative for view; reflect the view directions with envmap.reflect and "
            "look up the reflected directions instead"
        )
    out = output[0]
    tangent = (
        None
        if t_faces is None
        else _lib._glossy_lookup(t_faces.to(faces.dtype), solid_angle, directions, exponent, *scalars, view)[0]
    )
    if t_dir is not None or t_exp is not None:
        n, _, c, s, _ = faces.shape
        p = directions.shape[1]
        per_channel = faces.movedim(2, 1).reshape(n * c, 2, 1, s, s)
        rep = lambda x: None if x is None else x.unsqueeze(1).expand(n, c, *x.shape[1:]).reshape(n * c, *x.shape[1:])  # noqa: E731
        args = (solid_angle, rep(directions), rep(exponent), *scalars)
        _, table = _lib._glossy_lookup(per_channel, *args, rep(view))
        mask = [False, t_dir is not None, t_exp is not None]
        _, d_dir, d_exp = _lib._glossy_lookup_backward(
            out.new_ones((n * c, 1, p)), per_channel, table, *args, rep(view), mask
        )
        if mask[1]:
            tangent = add(tangent, (d_dir.reshape(n, c, p, 3) * t_dir.unsqueeze(1)).sum(-1).to(out.dtype))
        if mask[2]:
            tangent = add(tangent, (d_exp.reshape(n, c, p) * t_exp.unsqueeze(1)).to(out.dtype))
    return tangent, None


def _glossy_vmap(info, in_dims, faces, solid_angle, directions, exponent, *rest):
    *scalars, view = rest
    if in_dims[1] is not None:
        raise NotImplementedError("_glossy_lookup: vmap over solid_angle is not supported (it is one (S, S) table)")
    b = info.batch_size
    f_dim, d_dim, e_dim, v_dim = in_dims[0], in_dims[2], in_dims[3], in_dims[-1]
    if f_dim is None:
        # one environment, many lookups: fold the batch into the lookups (P); the table is built once
        n, p = logical_shape(directions, d_dim)[:2]
        dirs = batch_first(directions, d_dim, b).movedim(0, 1).reshape(n, b * p, 3)
        exps = batch_first(exponent, e_dim, b).movedim(0, 1).reshape(n, b * p)
        if view is not None and (v_dim is not None or view.shape[1] != 1):
            view = batch_first(view, v_dim, b).expand(b, n, p, 3).movedim(0, 1).reshape(n, b * p, 3)
        out, table = _lib._glossy_lookup(faces, solid_angle, dirs, exps, *scalars, view)
        return (out.reshape(n, out.shape[1], b, p), table), (2, None)
    faces = faces.movedim(f_dim, 0)
    n = faces.shape[1]
    fold = lambda x, d: batch_first(x, d, b).reshape(b * n, *logical_shape(x, d)[1:])  # noqa: E731
    view = None if view is None else fold(view, v_dim)
    out, table = _lib._glossy_lookup(
        fold(faces, 0), solid_angle, fold(directions, d_dim), fold(exponent, e_dim), *scalars, view
    )
    (out, _), (table, _) = batched_out(out, b), batched_out(table, b)
    return (out, table), (0, 0)


_func.register_autograd(
    "torchsat::_glossy_lookup",
    _glossy_backward_formula,
    setup_context=_glossy_setup_context,
    jvp=_glossy_jvp,
    vmap=_glossy_vmap,
)


def _glossy_bwd_setup_context(ctx, inputs, output) -> None:
    pass


def _glossy_bwd_backward(ctx, *grads, ops: _OpSet | None = None):
    raise NotImplementedError(
        "glossy_lookup: double backward is not supported by the glossy lookup operator; the tensor-op path "
        "(torchsat.envmap.lookup._glossy_lookup_composite) is twice differentiable through the faces"
    )


def _glossy_bwd_jvp(ctx, inputs, output, *tangents):
    raise NotImplementedError(
        "glossy_lookup: forward-mode derivatives of its gradients (as double backward) are not supported on the "
        "CPU fast path"
    )


def _glossy_bwd_vmap(info, in_dims, grad, faces, table, solid_angle, directions, exponent, *rest):
    # every gradient comes back per sample: fold the batch into N, expanding what is not batched
    *scalars, view, mask = rest
    if in_dims[3] is not None:
        raise NotImplementedError("_glossy_lookup: vmap over solid_angle is not supported (it is one (S, S) table)")
    b = info.batch_size
    per_sample = (grad, faces, table, directions, exponent, view)
    dims = (*in_dims[:3], *in_dims[4:6], in_dims[-2])
    n = logical_shape(faces, in_dims[1])[0]
    grad, faces, table, directions, exponent, view = (
        None if x is None else batch_first(x, d, b).reshape(b * n, *logical_shape(x, d)[1:])
        for x, d in zip(per_sample, dims)
    )
    outs = _lib._glossy_lookup_backward(grad, faces, table, solid_angle, directions, exponent, *scalars, view, mask)
    outs, out_dims = zip(*(batched_out(o, b) for o in outs))
    return tuple(outs), tuple(out_dims)


_func.register_autograd(
    "torchsat::_glossy_lookup_backward",
    _glossy_bwd_backward,
    setup_context=_glossy_bwd_setup_context,
    jvp=_glossy_bwd_jvp,
    vmap=_glossy_bwd_vmap,
)


# ------------------------------------------------------------------- device-generic twins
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
    """The name of the device-generic twin of ``torchsat::<op>`` (``box_filter`` -> ``_box_filter_generic``)."""
    return f"_{op.lstrip('_')}_generic"


for _op, (_fake, _backward, _setup) in _GENERIC_TWINS.items():
    torch.library.register_fake(f"torchsat::{generic_name(_op)}")(_fake)
    torch.library.register_autograd(
        f"torchsat::{generic_name(_op)}", functools.partial(_backward, ops=_GENERIC), setup_context=_setup
    )
