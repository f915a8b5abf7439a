"""``torch.func`` support (grad, vjp, jacrev, jvp, jacfwd, vmap) for the ``torch.ops.torchsat`` operators.

Why this module exists: ``torch.library.register_autograd`` (torch 2.13) wraps an
operator's formulas in a generated ``autograd.Function`` without ``setup_context``, ``jvp`` or
``vmap``. functorch refuses such a Function ("it must override the setup_context staticmethod"),
so ``torch.func.grad`` / ``jacrev`` through the operators fail; forward-mode AD silently gives
zero tangents (the generated kernel takes its no-grad path for a dual input that does not require
grad); and ``vmap`` falls back to a per-sample loop (pytorch/pytorch issues 168393, 170834 and
179652). ``register_autograd`` below works around all three without touching the operators'
schemas or C++ kernels:

* plain autograd still runs the Function that ``torch.library`` generates from the formulas in
  :mod:`torchsat.ops` (so eager, ``torch.compile`` and ``torch.export`` behave as before);
* a second kernel, at the ``FuncTorchDynamicLayerFrontMode`` dispatch key (reached only while a
  ``torch.func`` transform is active), applies a full ``autograd.Function`` built from the same
  formulas plus a ``jvp`` formula and a ``vmap`` rule. functorch handles such a Function like
  any other (it lowers the transform levels one by one, calling ``vmap`` at a vmap level and
  ``forward``/``backward``/``jvp`` at the autograd levels), and since the backward formulas call
  the registered backward operators, which get the same treatment, double backward composes;
* under ``torch.autograd.forward_ad`` the ``Autograd`` kernel applies that Function too.

The ``vmap`` rules fold the vmapped dimension into the leading dimensions the operators accept,
so ``vmap`` calls each operator once on the whole batch. When PyTorch's generated Function gains
``setup_context`` (and custom operators get jvp / batching registration), this module can go and
the formulas can move to ``torch.library.register_autograd`` / ``register_vmap`` directly.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor
from torch._C._functorch import TransformType, _unwrap_batched
from torch._functorch.autograd_function import VmapInfo
from torch._functorch.predispatch import _add_batch_dim
from torch._functorch.pyfunctorch import retrieve_current_functorch_interpreter
from torch._library.autograd import Info, make_autograd_impl
from torch.autograd import forward_ad

_LIB = torch.library.Library("torchsat", "FRAGMENT")


def register_autograd(
    qualname: str,
    backward: Callable,
    *,
    setup_context: Callable,
    jvp: Callable,
    vmap: Callable,
) -> type[torch.autograd.Function]:
    """Register ``backward``/``setup_context`` like ``torch.library.register_autograd``, plus torch.func support.

    Args:
        qualname: ``"torchsat::name"`` of an operator with a functional schema.
        backward: the backward formula, as for ``torch.library.register_autograd``.
        setup_context: what the backward formula saves, as for ``torch.library.register_autograd``.
        jvp: ``jvp(ctx, inputs, output, *tangents) -> tangent(s) of the output(s)``, with
            ``inputs`` the operator's arguments (defaults filled in), ``output`` its result and one
            tangent (or None) per argument. Raise ``NotImplementedError`` where there is no formula.
        vmap: ``vmap(info, in_dims, *inputs) -> (output, out_dims)``, the ``autograd.Function.vmap``
            contract; it must call the operator once on the batch.

    Returns:
        The ``autograd.Function`` applied under ``torch.func`` transforms and forward-mode AD.
    """
    namespace, name = qualname.split("::")
    op = getattr(getattr(torch.ops, namespace), name).default
    schema = op._schema

    def forward(*args):
        with torch._C._AutoDispatchBelowAutograd():
            return op(*args)

    def setup(ctx, inputs, output) -> None:
        setup_context(ctx, inputs, output)
        if forward_ad._current_level >= 0:  # forward mode (torch.func.jvp runs on forward_ad too)
            # for jvp: the tensor arguments and outputs
            outs = output if isinstance(output, tuple) else (output,)
            ctx.jvp_layout = [a if not isinstance(a, Tensor) else _SAVED for a in inputs]
            ctx.save_for_forward(*[a for a in inputs if isinstance(a, Tensor)], *outs)
            ctx.n_out = len(outs)

    def fn_jvp(ctx, *tangents):
        saved = list(ctx.saved_tensors)
        outs = saved[len(saved) - ctx.n_out :]
        it = iter(saved)
        inputs = [next(it) if a is _SAVED else a for a in ctx.jvp_layout]
        return jvp(ctx, inputs, outs[0] if ctx.n_out == 1 else tuple(outs), *tangents)

    fn = type(
        f"{name}_function",
        (torch.autograd.Function,),
        {
            "__doc__": f"``torch.ops.{namespace}.{name}`` as an ``autograd.Function`` for torch.func (see {__name__}).",
            "forward": staticmethod(forward),
            "setup_context": staticmethod(setup),
            "backward": staticmethod(backward),
            "jvp": staticmethod(fn_jvp),
            "vmap": staticmethod(vmap),
        },
    )
    generated = make_autograd_impl(op, Info(backward, setup_context))
    # the dispatcher drops trailing arguments equal to their defaults; the formulas want them all
    defaults = [a.default_value if a.has_default_value() else None for a in schema.arguments]

    def autograd_kernel(keyset, *args):
        if forward_ad._current_level >= 0:
            return fn.apply(*args, *defaults[len(args) :])
        return generated(keyset, *args)

    def functorch_kernel(keyset, *args):
        args = (*args, *defaults[len(args) :])
        interpreter = retrieve_current_functorch_interpreter()
        if interpreter.key() == TransformType.Vmap:
            return _apply_vmap_rule(interpreter, vmap, fn, args)
        return fn.apply(*args)

    _LIB.impl(name, autograd_kernel, "Autograd", with_keyset=True)
    _LIB.impl(name, functorch_kernel, "FuncTorchDynamicLayerFrontMode", with_keyset=True)
    return fn


_SAVED = object()


def _apply_vmap_rule(interpreter, rule: Callable, fn: type[torch.autograd.Function], args: tuple):
    """What ``fn.apply(*args)`` does at a vmap level, minus its generic machinery.

    ``autograd.Function.apply`` under vmap dispatches the ``custom_function_call`` higher-order op
    and unwraps and rewraps its arguments through pytrees: about half of what a vmapped call of a
    small operator costs beyond ``vmap`` of a plain tensor op (``docs/func.md``). The operators
    take flat arguments, so this unwraps them one by one, calls the rule one level down and wraps
    its outputs.
    """
    level = interpreter.level()
    unwrapped, in_dims = [], []
    grad = False
    for a in args:
        value, bdim = _unwrap_batched(a, level) if isinstance(a, Tensor) else (a, None)
        unwrapped.append(value)
        in_dims.append(bdim)
        grad = grad or (isinstance(value, Tensor) and value.requires_grad)
    with interpreter.lower():
        if all(d is None for d in in_dims):  # nothing batched at this level
            return fn.apply(*unwrapped)
        info = VmapInfo(batch_size=interpreter.batch_size(), randomness=interpreter.randomness())
        if grad or forward_ad._current_level >= 0 or torch._C._functorch.peek_interpreter_stack() is not None:
            out, out_dims = rule(info, tuple(in_dims), *unwrapped)
        else:
            # plain tensors that need no derivative, no transform below: the operators' autograd
            # kernels would only redispatch (about 4 us each)
            with torch._C._AutoDispatchBelowAutograd():
                out, out_dims = rule(info, tuple(in_dims), *unwrapped)
    if isinstance(out, tuple):
        return tuple(o if d is None else _add_batch_dim(o, d, level) for o, d in zip(out, out_dims))
    return out if out_dims is None else _add_batch_dim(out, out_dims, level)


def plain(x: Tensor) -> Tensor:
    """The tensor under any ``torch.func`` wrappers: all samples of a vmapped one, no grad tracking.

    For data-dependent argument checks (``bool(...)`` on a vmapped tensor is an error): checking
    the whole batch at once raises the same error for a bad sample.
    """
    if torch.compiler.is_compiling():  # value checks are skipped while compiling
        return x
    while torch._C._functorch.is_functorch_wrapped_tensor(x):
        x = torch._C._functorch.get_unwrapped(x)
    return x


def transformed() -> bool:
    """Whether a ``torch.func`` transform or a ``forward_ad`` level is active (derivatives ``requires_grad`` hides)."""
    return torch._C._functorch.peek_interpreter_stack() is not None or forward_ad._current_level >= 0


def is_channels_last(x: Tensor) -> bool:
    """Whether ``x`` is a 4-d channels-last tensor that is not also contiguous (False under vmap: no strides)."""
    if x.dim() != 4:
        return False
    if not torch.compiler.is_compiling():
        # the layout of a grad-tracking wrapper is that of the tensor it wraps; a vmapped one has none
        while torch._C._functorch.is_functorch_wrapped_tensor(x):
            if torch._C._functorch.is_batchedtensor(x):
                return False
            x = torch._C._functorch.get_unwrapped(x)
    return x.is_contiguous(memory_format=torch.channels_last) and not x.is_contiguous()


def memory_format(x: Tensor) -> torch.memory_format:
    """The memory format of an op's image-shaped results for an image ``x`` (the C++ ``result_format``)."""
    return torch.channels_last if is_channels_last(x) else torch.contiguous_format


def to_channels_last(x: Tensor | None, channels_last: bool) -> Tensor | None:
    """``x`` in the channels-last layout when ``channels_last`` (the layout of the tensor it belongs to)."""
    return x.contiguous(memory_format=torch.channels_last) if channels_last and x is not None else x


# ------------------------------------------------------------------------------ vmap helpers
def batch_first(x: Tensor | None, bdim: int | None, size: int) -> Tensor | None:
    """``x`` with its vmapped dimension first, or expanded (a view) to ``size`` along a new first one."""
    if x is None:
        return None
    if bdim == 0:
        return x
    return x.movedim(bdim, 0) if bdim is not None else x.expand(size, *x.shape)


def batch_padded(x: Tensor | None, bdim: int | None, ndim: int, expand: int | None = None) -> Tensor | None:
    """``x`` as ``(B or 1, 1, ..., *x.shape)`` with ``ndim`` dimensions after the first.

    A tensor that broadcasts to the last dimensions of a per-sample shape of ``ndim`` dimensions
    then broadcasts to the batched shape. ``expand`` expands the first dimension (a view) for an
    unbatched ``x``, for outputs that must come back per sample.
    """
    if x is None:
        return None
    x = x.movedim(bdim, 0) if bdim is not None else x.unsqueeze(0)
    x = x.reshape(x.shape[0], *([1] * (ndim - (x.dim() - 1))), *x.shape[1:])
    return x.expand(expand, *x.shape[1:]) if bdim is None and expand is not None else x


def batch_broadcast(size: int, in_dims, first: Tensor, *rest: Tensor | None) -> tuple[Tensor | None, ...]:
    """Fold the vmapped dimension into the leading dimension of ``first`` and of what broadcasts to it.

    ``first`` comes back as ``(B, *per_sample)`` (:func:`batch_first`), each of ``rest`` as
    ``(B or 1, 1, ..., *its shape)`` with as many dimensions (:func:`batch_padded`): the
    arguments that broadcast to one sample of ``first`` broadcast to the batch. ``in_dims``
    holds the vmapped dimension of ``first`` and then of each of ``rest``.
    """
    x = batch_first(first, in_dims[0], size)
    return x, *(batch_padded(a, d, x.dim() - 1) for a, d in zip(rest, in_dims[1:]))


def batch_broadcast_right(size: int, in_dims, first: Tensor, *rest: Tensor | None) -> tuple[Tensor | None, ...]:
    """:func:`batch_broadcast` for operators that broadcast ``rest`` to ``first`` from the right.

    An unbatched argument then broadcasts to the batch as it is: it is passed on unchanged (under
    vmap each tensor op costs about 10 us, against 2-3 ms for a 64 x 3 x 128² box_filter batch).
    """
    x = batch_first(first, in_dims[0], size)
    return x, *(a if d is None else batch_padded(a, d, x.dim() - 1) for a, d in zip(rest, in_dims[1:]))


def fold(x: Tensor) -> Tensor:
    """A ``(B, N, ...)`` tensor as ``(B * N, ...)``: the vmapped batch folded into the operator's batch."""
    return x.reshape(x.shape[0] * x.shape[1], *x.shape[2:])


def batched_out(x: Tensor, batch: int) -> tuple[Tensor, int | None]:
    """A folded ``(B * N, ...)`` output as ``(B, N, ...)`` with out_dim 0; an empty placeholder as unbatched."""
    if x.dim() == 1 and x.numel() == 0:
        return x, None
    return x.reshape(batch, x.shape[0] // batch, *x.shape[1:]), 0


def logical_shape(x: Tensor, bdim: int | None) -> tuple[int, ...]:
    """The per-sample shape of ``x`` (its shape without the vmapped dimension)."""
    return tuple(x.shape) if bdim is None else tuple(x.shape[:bdim]) + tuple(x.shape[bdim + 1 :])


def save(ctx, *tensors: Tensor | None, **attrs) -> None:
    """The usual ``setup_context``: ``attrs`` on ``ctx``, ``tensors`` saved, no materialised zero gradients."""
    for name, value in attrs.items():
        setattr(ctx, name, value)
    ctx.save_for_backward(*tensors)
    ctx.set_materialize_grads(False)


def masked(values, mask) -> tuple:
    """``values`` with None where ``mask`` is False (the gradients nobody asked for)."""
    return tuple(v if m else None for v, m in zip(values, mask))


def zeros_for_none(tangents, outputs) -> tuple[Tensor, ...]:
    """The tangents of ``outputs``, zeros where a tangent is None (an op's tuple of results needs all)."""
    return tuple(t if t is not None else torch.zeros_like(o) for t, o in zip(tangents, outputs))


def add(a: Tensor | None, b: Tensor | None) -> Tensor | None:
    """``a + b`` where None is zero."""
    if a is None:
        return b
    return a if b is None else a + b
