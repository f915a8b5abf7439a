"""Fake kernels and autograd of ``_glossy_lookup`` and ``_glossy_lookup_backward``.

``_glossy_tent_lookup`` and its backward (separable tents read from a second-order table instead
of boxes; same arguments, a table with one more node per axis) get the same registrations.
"""

from __future__ import annotations

import functools

import torch
from torch import Tensor

from torchsat import _checks, _func
from torchsat._func import add, batch_first, batched_out, logical_shape
from torchsat.ops._common import _NATIVE, _lib, _OpSet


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


def _glossy_table_shape(faces: Tensor, tent: bool = False) -> tuple[int, ...]:
    n, _, c, s, _ = faces.shape
    group = 4 if c + 1 <= 4 else 8
    m = s + 2 if tent else s + 1
    return (n, 2, m, m, -(-(c + 1) // group) * group)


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
    _checks.same_device(view, "view", directions, "directions", fn)


# scalars: extent, seam_band, min_box_texels, max_half_angle, min_den, widths, weights
@torch.library.register_fake("torchsat::_glossy_lookup")
def _glossy_lookup_fake(faces, solid_angle, directions, exponent, *scalars, view=None, _tent=False):
    if len(scalars) == 8:  # view given positionally
        *scalars, view = scalars
    fn = "_glossy_tent_lookup" if _tent else "_glossy_lookup"
    _check_glossy_args(faces, solid_angle, directions, exponent, scalars[5], scalars[6], fn)
    _check_glossy_view(view, directions, fn)
    n, p = directions.shape[:2]
    out = faces.new_empty((n, faces.shape[2], p))
    return out, faces.new_empty(_glossy_table_shape(faces, _tent), dtype=torch.float64)


@torch.library.register_fake("torchsat::_glossy_lookup_backward")
def _glossy_lookup_backward_fake(grad, faces, table, solid_angle, directions, exponent, *rest, _tent=False):
    *scalars, view, output_mask = rest
    fn = "_glossy_tent_lookup_backward" if _tent else "_glossy_lookup_backward"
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


def _glossy_backward_formula(
    ctx, grad: Tensor | None, _grad_table: Tensor | None, *, ops: _OpSet | None = None, _tent: bool = False
):
    ops = ops or _NATIVE
    backward = _lib._glossy_tent_lookup_backward if _tent else ops.glossy_lookup_backward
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
    g_faces, g_dir, g_exp = backward(
        grad, faces, table, solid_angle, directions, exponent, *ctx.scalars, view, mask
    )
    grads = (g_faces if mask[0] else None, None, g_dir if mask[1] else None, g_exp if mask[2] else None)
    return grads + (None,) * (len(needs) - 4)


def _glossy_jvp(ctx, inputs, output, t_faces, _t_solid, t_dir, t_exp, *rest, _tent=False):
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
    fwd = _lib._glossy_tent_lookup if _tent else _lib._glossy_lookup
    bwd = _lib._glossy_tent_lookup_backward if _tent else _lib._glossy_lookup_backward
    tangent = (
        None
        if t_faces is None
        else fwd(t_faces.to(faces.dtype), solid_angle, directions, exponent, *scalars, view)[0]
    )
    if t_dir is not None or t_exp is not None:
        n, _, c, s, _ = faces.shape
        p = directions.shape[1]
        per_channel = faces.movedim(2, 1).reshape(n * c, 2, 1, s, s)
        rep = lambda x: None if x is None else x.unsqueeze(1).expand(n, c, *x.shape[1:]).reshape(n * c, *x.shape[1:])  # noqa: E731
        args = (solid_angle, rep(directions), rep(exponent), *scalars)
        _, table = fwd(per_channel, *args, rep(view))
        mask = [False, t_dir is not None, t_exp is not None]
        _, d_dir, d_exp = bwd(
            out.new_ones((n * c, 1, p)), per_channel, table, *args, rep(view), mask
        )
        if mask[1]:
            tangent = add(tangent, (d_dir.reshape(n, c, p, 3) * t_dir.unsqueeze(1)).sum(-1).to(out.dtype))
        if mask[2]:
            tangent = add(tangent, (d_exp.reshape(n, c, p) * t_exp.unsqueeze(1)).to(out.dtype))
    return tangent, None


def _glossy_vmap(info, in_dims, faces, solid_angle, directions, exponent, *rest, _tent=False):
    *scalars, view = rest
    fwd = _lib._glossy_tent_lookup if _tent else _lib._glossy_lookup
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
        out, table = fwd(faces, solid_angle, dirs, exps, *scalars, view)
        return (out.reshape(n, out.shape[1], b, p), table), (2, None)
    faces = faces.movedim(f_dim, 0)
    n = faces.shape[1]
    fold = lambda x, d: batch_first(x, d, b).reshape(b * n, *logical_shape(x, d)[1:])  # noqa: E731
    view = None if view is None else fold(view, v_dim)
    out, table = fwd(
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


def _glossy_bwd_vmap(info, in_dims, grad, faces, table, solid_angle, directions, exponent, *rest, _tent=False):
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
    bwd = _lib._glossy_tent_lookup_backward if _tent else _lib._glossy_lookup_backward
    outs = bwd(grad, faces, table, solid_angle, directions, exponent, *scalars, view, mask)
    outs, out_dims = zip(*(batched_out(o, b) for o in outs))
    return tuple(outs), tuple(out_dims)


_func.register_autograd(
    "torchsat::_glossy_lookup_backward",
    _glossy_bwd_backward,
    setup_context=_glossy_bwd_setup_context,
    jvp=_glossy_bwd_jvp,
    vmap=_glossy_bwd_vmap,
)


def _register_tent() -> None:
    tent = functools.partial
    torch.library.register_fake("torchsat::_glossy_tent_lookup")(tent(_glossy_lookup_fake, _tent=True))
    torch.library.register_fake("torchsat::_glossy_tent_lookup_backward")(
        tent(_glossy_lookup_backward_fake, _tent=True)
    )
    _func.register_autograd(
        "torchsat::_glossy_tent_lookup",
        tent(_glossy_backward_formula, _tent=True),
        setup_context=_glossy_setup_context,
        jvp=tent(_glossy_jvp, _tent=True),
        vmap=tent(_glossy_vmap, _tent=True),
    )
    _func.register_autograd(
        "torchsat::_glossy_tent_lookup_backward",
        _glossy_bwd_backward,
        setup_context=_glossy_bwd_setup_context,
        jvp=_glossy_bwd_jvp,
        vmap=tent(_glossy_bwd_vmap, _tent=True),
    )


_register_tent()
