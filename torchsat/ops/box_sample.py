"""Fake kernels and autograd of ``box_sample`` and ``_box_sample_backward``."""

from __future__ import annotations

import torch
from torch import Tensor

from torchsat import _func
from torchsat._func import add, batch_first, batch_padded, batched_out
from torchsat.ops._common import _NATIVE, _check_border, _expandable, _lib, _nonempty, _OpSet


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
