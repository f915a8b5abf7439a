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
ALGORITHMS = ("auto", "doubling")
BORDERS = ("zero", "normalize", "replicate", "reflect", "wrap")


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


torch.library.register_autograd("torchsat::sat", _sat_backward_formula, setup_context=_sat_setup_context)


def _sat_backward_setup_context(ctx, inputs, output) -> None:
    (grad,) = inputs
    ctx.grad_dtype = grad.dtype


def _sat_backward_backward(ctx, gg: Tensor):
    # _sat_backward is linear; its adjoint is sat itself.
    if not ctx.needs_input_grad[0]:
        return None
    return _lib.sat.default(gg.to(ctx.grad_dtype)).to(ctx.grad_dtype)


torch.library.register_autograd(
    "torchsat::_sat_backward", _sat_backward_backward, setup_context=_sat_backward_setup_context
)


# ------------------------------------------------------------------------------- box_sample
def _expandable(shape, target) -> bool:
    """Whether ``shape`` expands to ``target`` (the C++ ``at::is_expandable_to``)."""
    return len(shape) <= len(target) and all(s in (1, t) for s, t in zip(reversed(shape), reversed(target)))


def _nonempty(t: Tensor | None) -> bool:
    return t is not None and t.numel() > 0


def _check_border(border: str, fn: str) -> None:
    if border not in BORDERS:
        raise RuntimeError(
            f"{fn}(): border must be one of 'zero', 'normalize', 'replicate', 'reflect', 'wrap', but got '{border}'"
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
def _box_sample_fake(table: Tensor, grid: Tensor, half_size: Tensor, border: str = "zero") -> Tensor:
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


def _box_sample_backward_formula(ctx, grad: Tensor | None):
    table, grid, half_size = ctx.saved_tensors
    mask = list(ctx.needs_input_grad[:3])
    if grad is None or not any(mask):
        return None, None, None, None
    g_table, g_grid, g_half = _lib._box_sample_backward(grad, table, grid, half_size, ctx.border, mask)
    return (
        g_table if mask[0] else None,
        g_grid if mask[1] else None,
        g_half.sum_to_size(ctx.half_shape) if mask[2] else None,
        None,
    )


torch.library.register_autograd(
    "torchsat::box_sample", _box_sample_backward_formula, setup_context=_box_sample_setup_context
)


def _box_sample_bwd_setup_context(ctx, inputs, output) -> None:
    grad, table, grid, half_size, border, mask = inputs
    ctx.border = border
    ctx.mask = mask
    ctx.half_shape = half_size.shape
    ctx.save_for_backward(grad, table, grid, half_size)
    ctx.set_materialize_grads(False)


def _box_sample_bwd_backward(ctx, gg_table, gg_grid, gg_half):
    # grad_table = L(grid, half)^T grad is linear in grad: <gg, L^T grad> = <L gg, grad>, so its
    # derivative is box_sample(gg, ...) for grad and the grid/half gradient of that lookup.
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
    d_grad = _lib.box_sample(gg_table, grid, half_size, ctx.border) if needs[0] else None
    d_grid = d_half = None
    if needs[2] or needs[3]:
        _, d_grid, d_half = _lib._box_sample_backward(
            grad, gg_table, grid, half_size, ctx.border, [False, needs[2], needs[3]]
        )
        d_grid = d_grid if needs[2] else None
        d_half = d_half.sum_to_size(ctx.half_shape) if needs[3] else None
    return d_grad, None, d_grid, d_half, None, None


torch.library.register_autograd(
    "torchsat::_box_sample_backward", _box_sample_bwd_backward, setup_context=_box_sample_bwd_setup_context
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
    needs_r = ctx.needs_input_grad[1] or ctx.needs_input_grad[2]
    # The image gradient needs only the radii; the input is kept only for radius gradients.
    ctx.save_for_backward(input if needs_r else None, radius_y, radius_x)
    ctx.set_materialize_grads(False)


def _box_filter_backward_formula(ctx, grad: Tensor | None):
    input, radius_y, radius_x = ctx.saved_tensors
    mask = list(ctx.needs_input_grad[:3])
    if grad is None or not any(mask):
        return None, None, None, None, None, None
    # the radius gradients come back in the radii's own shapes
    g_in, g_ry, g_rx = _lib._box_filter_backward(grad, input, radius_y, radius_x, ctx.border, mask)
    return (
        g_in if mask[0] else None,
        g_ry if mask[1] else None,
        g_rx if mask[2] else None,
        None,
        None,
        None,
    )


torch.library.register_autograd(
    "torchsat::box_filter", _box_filter_backward_formula, setup_context=_box_filter_setup_context
)


def _box_filter_with_derivs_setup_context(ctx, inputs, output) -> None:
    input, radius_y, radius_x, border = inputs
    _out, deriv_y, deriv_x = output
    ctx.border = border
    ctx.iso = radius_x is None
    ctx.mark_non_differentiable(deriv_y, deriv_x)
    # The radius gradients are grad * deriv, with no second pass over a table. The input is only
    # passed on so that a double backward through them reaches the backward op's clear error.
    ctx.save_for_backward(input, radius_y, radius_x, deriv_y, None if ctx.iso else deriv_x)
    ctx.set_materialize_grads(False)


def _box_filter_with_derivs_backward(ctx, grad: Tensor | None, _g_dy, _g_dx):
    input, radius_y, radius_x, deriv_y, deriv_x = ctx.saved_tensors
    mask = list(ctx.needs_input_grad[:3])
    if ctx.iso:
        radius_x, mask[2] = radius_y, False
    if grad is None or not any(mask):
        return None, None, None, None
    g_in, g_ry, g_rx = _lib._box_filter_backward(
        grad, input, radius_y, radius_x, ctx.border, mask, deriv_y=deriv_y, deriv_x=deriv_x
    )
    return (g_in if mask[0] else None, g_ry if mask[1] else None, g_rx if mask[2] else None, None)


torch.library.register_autograd(
    "torchsat::_box_filter_with_derivs",
    _box_filter_with_derivs_backward,
    setup_context=_box_filter_with_derivs_setup_context,
)


def _box_filter_bwd_setup_context(ctx, inputs, output) -> None:
    grad, input, radius_y, radius_x, border, mask, *_derivs = inputs
    ctx.border = border
    ctx.save_for_backward(grad, radius_y, radius_x)
    ctx.set_materialize_grads(False)


def _box_filter_bwd_backward(ctx, gg_input, gg_ry, gg_rx):
    # grad_input = L(r)^T grad: its derivative is box_filter(gg) for grad and the radius gradient
    # of box_filter(gg) paired with grad.
    grad, radius_y, radius_x = ctx.saved_tensors
    if _nonempty(gg_ry) or _nonempty(gg_rx):
        raise NotImplementedError(
            "box_filter: double backward through the radius gradients is not supported; only the image "
            "path is twice differentiable"
        )
    needs = ctx.needs_input_grad
    if gg_input is None or not (needs[0] or needs[2] or needs[3]):
        return None, None, None, None, None, None, None, None
    d_grad = _lib.box_filter(gg_input, radius_y, radius_x, ctx.border) if needs[0] else None
    d_ry = d_rx = None
    if needs[2] or needs[3]:
        _, d_ry, d_rx = _lib._box_filter_backward(
            grad, gg_input, radius_y, radius_x, ctx.border, [False, needs[2], needs[3]]
        )
        d_ry = d_ry if needs[2] else None
        d_rx = d_rx if needs[3] else None
    return d_grad, None, d_ry, d_rx, None, None, None, None


torch.library.register_autograd(
    "torchsat::_box_filter_backward", _box_filter_bwd_backward, setup_context=_box_filter_bwd_setup_context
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


def _glossy_backward_formula(ctx, grad: Tensor | None, _grad_table: Tensor | None):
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
    g_faces, g_dir, g_exp = _lib._glossy_lookup_backward(
        grad, faces, table, solid_angle, directions, exponent, *ctx.scalars, view, mask
    )
    grads = (g_faces if mask[0] else None, None, g_dir if mask[1] else None, g_exp if mask[2] else None)
    return grads + (None,) * (len(needs) - 4)


torch.library.register_autograd(
    "torchsat::_glossy_lookup", _glossy_backward_formula, setup_context=_glossy_setup_context
)


def _glossy_bwd_setup_context(ctx, inputs, output) -> None:
    pass


def _glossy_bwd_backward(ctx, *grads):
    raise NotImplementedError(
        "glossy_lookup: double backward is not supported on the CPU fast path; the tensor-op path "
        "(torchsat.envmap._glossy_lookup_composite) is twice differentiable through the faces"
    )


torch.library.register_autograd(
    "torchsat::_glossy_lookup_backward", _glossy_bwd_backward, setup_context=_glossy_bwd_setup_context
)
