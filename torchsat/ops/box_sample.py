"""Fake kernels and autograd of ``box_sample`` and ``_box_sample_backward``."""

from __future__ import annotations

import torch
from torch import Tensor

from torchsat import _func
from torchsat._func import (
    add,
    batch_broadcast,
    batch_first,
    batched_out,
    fold,
    logical_shape,
    masked,
    save,
    zeros_for_none,
)
from torchsat.ops._common import _NATIVE, _check_border, _expandable, _lib, _nonempty, _OpSet


def _sample_full(table: Tensor, grid: Tensor) -> list[int]:
    """The output's grid shape ``(N, [K,] Ho, Wo, 2)``, to which ``half_size`` broadcasts."""
    return [table.shape[0], *grid.shape[1:]]


def _check_sample_args(table: Tensor, grid: Tensor, half_size: Tensor, fn: str) -> None:
    if table.dim() != 4:
        raise RuntimeError(f"{fn}(): expected table of shape (N, C, H+1, W+1), but got shape {list(table.shape)}")
    if table.dtype not in (torch.float32, torch.float64):
        raise RuntimeError(
            f"{fn}(): expected table of dtype torch.float32 or torch.float64, but got {table.dtype} "
            "(build it with torchsat.sat(x, dtype=torch.float64))"
        )
    if grid.dim() not in (4, 5) or grid.shape[-1] != 2:
        raise RuntimeError(
            f"{fn}(): expected grid of shape (N, Ho, Wo, 2) or (N, K, Ho, Wo, 2), but got shape {list(grid.shape)}"
        )
    if grid.dtype not in (torch.float32, torch.float64):
        raise RuntimeError(f"{fn}(): expected grid of dtype torch.float32 or torch.float64, but got {grid.dtype}")
    if half_size.dtype != grid.dtype:
        raise RuntimeError(
            f"{fn}(): expected half_size of dtype {grid.dtype} (the dtype of grid), but got {half_size.dtype}"
        )
    if grid.shape[0] != table.shape[0] and grid.shape[0] != 1:
        raise RuntimeError(
            f"{fn}(): expected grid batch size {table.shape[0]} (the batch size of table) or 1, but got "
            f"{grid.shape[0]}"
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
    c = table.shape[1]
    if grid.dim() == 5 and (grid.shape[1] != 0 if c == 0 else grid.shape[1] % c != 0):
        raise RuntimeError(
            f"{fn}(): expected per-channel grid (N, K, Ho, Wo, 2) with K a multiple of the table's C = {c} "
            f"(K / C boxes per channel), but got K = {grid.shape[1]}"
        )
    full = _sample_full(table, grid)
    if not _expandable(half_size.shape, full):
        form = "(N, K, Ho, Wo, 2)" if grid.dim() == 5 else "(N, Ho, Wo, 2)"
        raise RuntimeError(
            f"{fn}(): expected half_size broadcastable to {form} = {full}, but got shape {list(half_size.shape)}"
        )


def _half_grad_shape(table: Tensor, grid: Tensor, half_size: Tensor) -> list[int]:
    """The shape of ``_box_sample_backward``'s half-size gradient (``half_grad_shape`` in box_checks.h).

    The output's grid shape, with batch size 1 when ``half_size`` is shared by the batch.
    """
    full = _sample_full(table, grid)
    if full[0] != 1 and (half_size.dim() < len(full) or half_size.shape[0] == 1):
        full[0] = 1
    return full


@torch.library.register_fake("torchsat::box_sample")
def _box_sample_fake(table: Tensor, grid: Tensor, half_size: Tensor, border: str = "zeros") -> Tensor:
    _check_border(border, "box_sample")
    _check_sample_args(table, grid, half_size, "box_sample")
    k = grid.shape[1] if grid.dim() == 5 else table.shape[1]
    return table.new_empty((table.shape[0], k, grid.shape[-3], grid.shape[-2]))


@torch.library.register_fake("torchsat::_box_sample_backward")
def _box_sample_backward_fake(grad, table, grid, half_size, border, output_mask):
    _check_border(border, "_box_sample_backward")
    _check_sample_args(table, grid, half_size, "_box_sample_backward")
    g_table = table.new_empty(table.shape) if output_mask[0] else table.new_empty((0,))
    g_grid = grid.new_empty(grid.shape) if output_mask[1] else grid.new_empty((0,))
    g_half = grid.new_empty(_half_grad_shape(table, grid, half_size)) if output_mask[2] else grid.new_empty((0,))
    return g_table, g_grid, g_half


def _box_sample_setup_context(ctx, inputs, output) -> None:
    table, grid, half_size, border = inputs
    save(ctx, table, grid, half_size, border=border, half_shape=half_size.shape)


def _box_sample_backward_formula(ctx, grad: Tensor | None, *, ops: _OpSet | None = None):
    ops = ops or _NATIVE
    table, grid, half_size = ctx.saved_tensors
    mask = list(ctx.needs_input_grad[:3])
    if grad is None or not any(mask):
        return None, None, None, None
    g_table, g_grid, g_half = ops.box_sample_backward(grad, table, grid, half_size, ctx.border, mask)
    return (*masked((g_table, g_grid, g_half.sum_to_size(ctx.half_shape) if mask[2] else None), mask), None)


def _per_channel_sample_derivs(table: Tensor, grid: Tensor, half_size: Tensor, border: str, mask):
    """d(output[n, k])/d(grid) and d(output[n, k])/d(half_size), each ``(N, K, Ho, Wo, 2)``.

    The backward operator sums them over the channels (and over the batch for a shared grid or
    half size); with a per-sample per-channel grid (the channels of one grid folded into the batch
    for the ``(N, Ho, Wo, 2)`` form) and a gradient of ones it returns them one by one: the same
    derivative cells the backward reads.
    """
    n, c = table.shape[:2]
    if grid.dim() == 5:
        full = _sample_full(table, grid)
        ones = table.new_ones(full[:-1])
        _, d_grid, d_half = _lib._box_sample_backward(
            ones, table, grid.expand(full), half_size.expand(full), border, [False, *mask]
        )
        return d_grid if mask[0] else None, d_half if mask[1] else None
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
        full = _sample_full(table, grid)
        for d, t in ((d_grid, t_grid), (d_half, t_half)):
            if d is not None:
                t = torch.broadcast_to(t.to(d.dtype), full)
                tangent = add(tangent, (d * (t if grid.dim() == 5 else t.unsqueeze(1))).sum(-1))
    return tangent.to(output.dtype)


def _sample_inputs(grid: Tensor, g_dim: int | None, half_size: Tensor, h_dim: int | None, b: int, n: int):
    """A vmapped grid and half size as ``(B, N, [K,] Ho, Wo, 2)`` (views: shared ones expanded)."""
    grid, half = batch_broadcast(b, (g_dim, h_dim), grid, half_size)
    spatial = grid.shape[2:]
    return grid.expand(b, n, *spatial), half.expand(b, n, *spatial)


def _box_sample_vmap(info, in_dims, table, grid, half_size, border):
    b = info.batch_size
    t_dim, g_dim, h_dim = in_dims[:3]
    n = table.shape[0 if t_dim is None else 1]
    grid, half = _sample_inputs(grid, g_dim, half_size, h_dim, b, n)
    if t_dim is None:
        # one table, many grids: fold the batch into the output rows (the table is not copied)
        rows = grid.dim() - 4  # the rows' dimension of a (N, [K,] Ho, Wo, 2) grid
        ho, wo = grid.shape[-3:-1]
        fold_rows = lambda x: x.movedim(0, rows).flatten(rows, rows + 1)  # noqa: E731
        out = _lib.box_sample(table, fold_rows(grid), fold_rows(half), border)
        return out.reshape(n, out.shape[1], b, ho, wo), 2
    table = table.movedim(t_dim, 0)
    out = _lib.box_sample(fold(table), fold(grid), fold(half), border)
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
    save(ctx, grad, table, grid, half_size, border=border, mask=mask, half_shape=half_size.shape)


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
    return zeros_for_none(tangents, output)


def _box_sample_bwd_vmap(info, in_dims, grad, table, grid, half_size, border, mask):
    # every gradient comes back per sample: fold the batch into N, expanding what is not batched,
    # then sum over N what the operator sums for a grid or half size shared by the batch
    b = info.batch_size
    g_dim, h_dim = in_dims[2], in_dims[3]
    grid_shape, half_shape = logical_shape(grid, g_dim), logical_shape(half_size, h_dim)
    grad, table = (batch_first(x, d, b) for x, d in zip((grad, table), in_dims))
    n = table.shape[1]
    grid_shared = grid_shape[0] == 1
    half_shared = len(half_shape) < len(grid_shape) or half_shape[0] == 1
    grid, half = _sample_inputs(grid, g_dim, half_size, h_dim, b, n)
    outs = _lib._box_sample_backward(fold(grad), fold(table), fold(grid), fold(half), border, mask)
    outs, dims = zip(*(batched_out(o, b) for o in outs))
    outs = list(outs)
    for i, shared in ((1, grid_shared), (2, half_shared)):
        if dims[i] is not None and shared and n != 1:
            outs[i] = outs[i].sum(1, keepdim=True)
    return tuple(outs), tuple(dims)


_func.register_autograd(
    "torchsat::_box_sample_backward",
    _box_sample_bwd_backward,
    setup_context=_box_sample_bwd_setup_context,
    jvp=_box_sample_bwd_jvp,
    vmap=_box_sample_bwd_vmap,
)
