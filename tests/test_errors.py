"""Bad inputs, one by one, for every public function and operator: a clear Python exception each.

Each row of :data:`BAD` is one mistake a user can make; the test calls it and checks the exception
type and that the message (``match=`` regex, searched in the full text) names the argument, what
was expected and what came. Rows of :data:`EDGE` are unusual but valid inputs (zero-size
dimensions, huge expanded views): they must work and return the right shape, or fail with a
Python exception (never a crash).

docs/errors.md is generated from these tables (with the first line of each actual message), and
``test_docs_table_is_current`` fails when it is stale. Regenerate it with::

    .venv/bin/python tests/test_errors.py > docs/errors.md

Inputs whose logical size is huge (expanded, stride-0 views, no memory) run under an address
space limit (:func:`test_large.address_space_limit`), so an operator that tries to materialise
them gets a clean allocation error instead of driving the machine into the OOM killer.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import torch
from _util import GiB, address_space_limit

import torchsat
from torchsat.ops import generic_name

ops = torch.ops.torchsat
DOCS = Path(__file__).resolve().parent.parent / "docs" / "errors.md"
HEADROOM = 4 * GiB  # address space each case may allocate


@dataclasses.dataclass(frozen=True)
class Bad:
    """One bad input: calling ``call`` must raise ``exc`` with a message matching ``match``."""

    func: str
    what: str
    call: Callable[[], Any]
    exc: type[BaseException] | tuple[type[BaseException], ...]
    match: str
    known_bug: str = ""  # non-empty: xfail(strict=True) with this reason, until the op is fixed


@dataclasses.dataclass(frozen=True)
class Edge:
    """An unusual valid input: ``call`` must return a tensor of ``shape`` (and ``dtype``)."""

    func: str
    what: str
    call: Callable[[], Any]
    shape: tuple[int, ...] | None  # None: a Python exception of type ``exc`` is accepted instead
    dtype: torch.dtype | None = None
    exc: type[BaseException] | None = None
    match: str = ""
    check: Callable[[torch.Tensor], None] | None = None  # value checks on the result
    finite: bool = True  # the result must be finite (else ``check`` says what it must be)
    known_bug: str = ""


def _r(*shape: int, dtype: torch.dtype = torch.float32, device: str = "cpu") -> torch.Tensor:
    g = torch.Generator().manual_seed(len(shape) * 1000 + sum(shape))
    x = torch.rand(shape, generator=g, dtype=torch.float64).to(dtype)
    return x.to(device)


def _int(*shape: int, dtype: torch.dtype = torch.uint8) -> torch.Tensor:
    g = torch.Generator().manual_seed(sum(shape) + 7)
    return torch.randint(0, 2 if dtype == torch.bool else 100, shape, generator=g).to(dtype)


def _assert(cond: torch.Tensor | bool) -> None:
    assert bool(cond)


def _huge(*shape: int, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """A tensor of logical ``shape`` that takes one element of memory (stride 0 everywhere)."""
    return torch.zeros((1,) * len(shape), dtype=dtype).expand(*shape)


# ------------------------------------------------------------------------------------ sat
def _sat_cases() -> list[Bad]:
    cases: list[Bad] = []
    forms: list[tuple[str, Callable[..., Any]]] = [
        ("torchsat.sat", lambda x, **kw: torchsat.sat(x, **kw)),
        ("torch.ops.torchsat.sat", lambda x, **kw: ops.sat(x, **kw)),
        ("torch.ops.torchsat._sat_generic", lambda x, **kw: ops._sat_generic(x, **kw)),
    ]
    for name, f in forms:
        cases += [
            Bad(
                name,
                "1-D input",
                lambda f=f: f(_r(5)),
                RuntimeError,
                r"sat\(\): expected input with at least 2 dimensions .*got 1 dimension\(s\) with shape \[5\]",
            ),
            Bad(
                name,
                "0-D input",
                lambda f=f: f(torch.tensor(1.0)),
                RuntimeError,
                r"sat\(\): expected input with at least 2 dimensions .*got 0 dimension\(s\)",
            ),
            Bad(
                name,
                "complex64 input",
                lambda f=f: f(_r(3, 3, dtype=torch.complex64)),
                RuntimeError,
                r"sat\(\): expected input to be a real floating, integer or bool tensor, "
                r"but got torch.complex64",
            ),
            Bad(
                name,
                "dtype narrower than the default (float64 input, dtype=float32)",
                lambda f=f: f(_r(3, 3, dtype=torch.float64), dtype=torch.float32),
                RuntimeError,
                r"sat\(\): dtype must be None, torch.float64 for input dtype torch.float64, "
                r"but got torch.float32",
            ),
            Bad(
                name,
                "integer dtype for float input (dtype=int32)",
                lambda f=f: f(_r(3, 3), dtype=torch.int32),
                RuntimeError,
                r"sat\(\): dtype must be None, torch.float32 or torch.float64 .*but got torch.int32",
            ),
            Bad(
                name,
                "dtype=float16 for uint8 input (inexact)",
                lambda f=f: f(_int(3, 3), dtype=torch.float16),
                RuntimeError,
                r"dtype must be None, torch.int64 or torch.float64 for input dtype torch.uint8, "
                r"but got torch.float16",
            ),
            Bad(
                name,
                "complex dtype=",
                lambda f=f: f(_r(3, 3), dtype=torch.complex128),
                RuntimeError,
                r"sat\(\): dtype must be .*but got torch.complex128",
            ),
            Bad(
                name,
                "unknown algorithm",
                lambda f=f: f(_r(3, 3), algorithm="fast"),
                RuntimeError,
                r"sat\(\): algorithm must be 'auto' or 'doubling', but got 'fast'",
            ),
            Bad(
                name,
                "algorithm=None",
                lambda f=f: f(_r(3, 3), algorithm=None),
                RuntimeError,
                r"argument 'algorithm' but instead found type 'NoneType'",
            ),
            Bad(
                name,
                "dtype given as a string",
                lambda f=f: f(_r(3, 3), dtype="float64"),
                RuntimeError,
                r"argument 'dtype' but instead found type 'str'",
            ),
            Bad(
                name,
                "a list instead of a tensor",
                lambda f=f: f([[1.0, 2.0], [3.0, 4.0]]),
                RuntimeError,
                r"Expected a value of type 'Tensor' for argument 'input' but instead found type 'list'",
            ),
        ]
    name = "torch.ops.torchsat._sat_backward"
    cases += [
        Bad(
            name,
            "1-D grad",
            lambda: ops._sat_backward(_r(5)),
            RuntimeError,
            r"_sat_backward\(\): expected grad with at least 2 dimensions .*but got shape \[5\]",
        ),
        Bad(
            name,
            "grad with H+1 = 0",
            lambda: ops._sat_backward(_r(0, 3)),
            RuntimeError,
            r"_sat_backward\(\): expected grad .*H\+1, W\+1 >= 1, but got shape \[0, 3\]",
        ),
        Bad(
            name,
            "int64 grad",
            lambda: ops._sat_backward(_int(3, 3, dtype=torch.int64)),
            RuntimeError,
            r"_sat_backward\(\): expected grad of dtype float32 or float64, but got torch.int64",
        ),
        Bad(
            name,
            "float16 grad",
            lambda: ops._sat_backward(_r(3, 3, dtype=torch.float16)),
            RuntimeError,
            r"_sat_backward\(\): expected grad of dtype float32 or float64, but got torch.float16",
        ),
    ]
    # What a user can hit with integer input and autograd: torch refuses requires_grad on
    # integer tensors, and sat's int64 output does not require grad.
    cases += [
        Bad(
            "torch (integer input)",
            "requires_grad=True on an integer tensor",
            lambda: torch.zeros(3, 3, dtype=torch.int64, requires_grad=True),
            RuntimeError,
            r"Only Tensors of floating point and complex dtype can require gradients",
        ),
        Bad(
            "torchsat.sat",
            "backward through the int64 table of an integer input",
            lambda: torchsat.sat(_int(3, 3)).sum().backward(),
            RuntimeError,
            r"element 0 of tensors does not require grad",
        ),
        Bad(
            "torchsat.sat",
            "output bytes overflow int64 (expanded 2^31 x 2^31 float64 input)",
            lambda: torchsat.sat(_huge(2**31, 2**31)),
            RuntimeError,
            r"sat\(\): the output table of shape .* would need more than 2\^63 bytes",
        ),
        Bad(
            "torchsat.sat",
            "output of 2^42 elements (expanded batch, 64 TiB)",
            lambda: torchsat.sat(_huge(2**40, 2, 2)),
            RuntimeError,
            r"(?i)(allocate|memory)",
        ),
    ]
    return cases


def _sat_edges() -> list[Edge]:
    out: list[Edge] = []
    for name, f in [("torchsat.sat", torchsat.sat), ("torch.ops.torchsat._sat_generic", ops._sat_generic)]:
        out += [
            Edge(name, "H = 0", lambda f=f: f(_r(0, 5)), (1, 6), torch.float32),
            Edge(name, "W = 0", lambda f=f: f(_r(5, 0)), (6, 1), torch.float32),
            Edge(name, "empty batch (0, 5, 5)", lambda f=f: f(_r(0, 5, 5)), (0, 6, 6), torch.float32),
            Edge(name, "uint8 (2, 0, 5)", lambda f=f: f(_int(2, 0, 5)), (2, 1, 6), torch.int64),
            Edge(name, "bool (1, 1)", lambda f=f: f(_int(1, 1, dtype=torch.bool)), (2, 2), torch.int64),
            Edge(
                name,
                "meta tensor (shape inference)",
                lambda f=f: f(_r(2, 3, 4, device="meta")),
                (2, 4, 5),
                torch.float32,
            ),
        ]
    out += [
        Edge(
            "torch.ops.torchsat._sat_backward",
            "grad (1, 1): H = W = 0",
            lambda: ops._sat_backward(_r(1, 1)),
            (0, 0),
            torch.float32,
        ),
        Edge(
            "torchsat.sat",
            "expanded 70000 x 70000 float64 input (39 GB table)",
            lambda: torchsat.sat(_huge(70000, 70000)),
            None,
            exc=RuntimeError,
            match=r"(?i)(allocate|memory)",
        ),
        Edge(
            "torchsat.sat",
            "expanded (46341, 46341) float32 view (> 2^31 elements, 8.6 GB table)",
            lambda: torchsat.sat(_huge(46341, 46341, dtype=torch.float32)),
            None,
            exc=RuntimeError,
            match=r"(?i)(allocate|memory)",
        ),
    ]
    return out


def _huge_box_check(image: torch.Tensor, border: str) -> Callable[[torch.Tensor], None]:
    """Value check for a box ~1e300 pixels wide centred on the image: the limit of the box mean."""
    planes = image.reshape(-1, *image.shape[-2:])
    if border in ("normalize", "symmetric", "wrap", "circular"):
        # Whole periods of the (mirrored) image, or the whole image for normalize: the mean.
        limit = planes.mean((-2, -1))
    elif border == "reflect":
        # Whole periods of the mirror without the edge pixels: edges count once, the rest twice.
        def weights(n: int) -> torch.Tensor:
            w = torch.full((n,), 2.0, dtype=image.dtype)
            w[0] = w[-1] = 1.0
            return w / w.sum()

        limit = torch.einsum("pij,i,j->p", planes, weights(planes.shape[-2]), weights(planes.shape[-1]))
    elif border == "replicate":
        # The replicated corner pixels fill all but a vanishing part of the box.
        limit = planes[:, [0, 0, -1, -1], [0, -1, 0, -1]].mean(-1)
    else:
        limit = torch.zeros(planes.shape[0], dtype=image.dtype)  # "zero": sum / huge area

    def check(out: torch.Tensor) -> None:
        got = out.reshape(limit.shape[0], -1)
        torch.testing.assert_close(got, limit[:, None].expand_as(got), rtol=1e-9, atol=1e-12)

    return check


# ------------------------------------------------------------------------------ box_filter
def _bf_cases() -> list[Bad]:
    x = _r(1, 2, 5, 6)
    one = torch.ones(())
    f = "torchsat.box_filter"
    bf = torchsat.box_filter
    pre = r"box_filter\(\): "
    cases = [
        Bad(
            f,
            "1-D input",
            lambda: bf(_r(5), 1.0),
            RuntimeError,
            pre + r"expected input with at least 2 dimensions \(\.\.\., H, W\), but got 1 dimension",
        ),
        Bad(
            f,
            "dtype=float64 for float32 input",
            lambda: bf(x, 1.0, dtype=torch.float64),
            TypeError,
            pre + r"dtype=torch.float64 is for integer input; floating input keeps its dtype \(torch.float32\)",
        ),
        Bad(
            f,
            "dtype=int32 for uint8 input",
            lambda: bf(_int(1, 1, 4, 4), 1.0, dtype=torch.int32),
            TypeError,
            pre + r"expected dtype to be None or a floating dtype, but got torch.int32",
        ),
        Bad(
            f,
            "NaN shift",
            lambda: bf(x, 1.0, shift=float("nan")),
            RuntimeError,
            pre + r"expected shift to be finite, but it contains NaN or Inf",
        ),
        Bad(
            f,
            "negative radius with a shift",
            lambda: bf(x, -1.0, shift=0.5),
            RuntimeError,
            pre + r"expected radius_y to be finite and >= 0, but got a minimum of -1.0",
        ),
        Bad(
            f,
            "complex64 input",
            lambda: bf(_r(1, 1, 4, 4, dtype=torch.complex64), 1.0),
            RuntimeError,
            pre + r"expected input of a floating dtype .*but got torch.complex64",
        ),
        Bad(
            f,
            "radius sequence of length 3",
            lambda: bf(x, (1.0, 2.0, 3.0)),
            RuntimeError,
            pre + r"expected radius as a number, a tensor or a pair \(ry, rx\), but got a sequence of length 3",
        ),
        Bad(
            f,
            "radius given as a string",
            lambda: bf(x, "1"),
            TypeError,
            pre + r"expected radius to be a number or a tensor, but got str",
        ),
        Bad(
            f,
            "radius=None",
            lambda: bf(x, None),
            TypeError,
            pre + r"expected radius to be a number or a tensor, but got NoneType",
        ),
        Bad(
            f,
            "radius=True",
            lambda: bf(x, True),
            TypeError,
            pre + r"expected radius to be a number or a tensor, but got bool",
        ),
        Bad(
            f,
            "negative radius",
            lambda: bf(x, -1.0),
            RuntimeError,
            pre + r"expected radius_y to be finite and >= 0, but got a minimum of -1",
        ),
        Bad(
            f,
            "NaN radius",
            lambda: bf(x, float("nan")),
            RuntimeError,
            pre + r"expected radius_y to be finite and >= 0, but it contains NaN or Inf",
        ),
        Bad(
            f,
            "infinite radius",
            lambda: bf(x, float("inf")),
            RuntimeError,
            pre + r"expected radius_y to be finite and >= 0, but it contains NaN or Inf",
        ),
        Bad(
            f,
            "negative rx in a pair",
            lambda: bf(x, (1.0, -0.5)),
            RuntimeError,
            pre + r"expected radius_x to be finite and >= 0, but got a minimum of -0.5",
        ),
        Bad(
            f,
            "radius tensor with one NaN",
            lambda: bf(x, torch.tensor([1.0, float("nan"), 1, 1, 1, 1])),
            RuntimeError,
            pre + r"expected radius_y to be finite and >= 0, but it contains NaN or Inf",
        ),
        Bad(
            f,
            "radius tensor with -Inf",
            lambda: bf(
                x,
                (one, torch.full((5, 1), -float("inf"))),
            ),
            RuntimeError,
            pre + r"expected radius_x to be finite and >= 0, but it contains NaN or Inf",
        ),
        Bad(
            f,
            "radius tensor with a negative element",
            lambda: bf(x, torch.full((5, 6), -2.0)),
            RuntimeError,
            pre + r"expected radius_y to be finite and >= 0, but got a minimum of -2",
        ),
        Bad(
            f,
            "radius shape (3, 1) not broadcastable to (1, 2, 5, 6)",
            lambda: bf(x, torch.ones(3, 1)),
            RuntimeError,
            pre + r"expected radius_y broadcastable to the input shape \[1, 2, 5, 6\], but got shape \[3, 1\]",
        ),
        Bad(
            f,
            "radius (2, 2, 5, 6) broadcasts with input but not to it",
            lambda: bf(x, torch.ones(2, 2, 5, 6)),
            RuntimeError,
            pre + r"expected radius_y broadcastable to the input shape .*got shape \[2, 2, 5, 6\]",
        ),
        Bad(
            f,
            "radius on another device (meta)",
            lambda: bf(x, torch.ones(5, 6, device="meta")),
            RuntimeError,
            pre + r"expected radius_y on the device of input \(cpu\), but got meta",
        ),
        Bad(
            f,
            "input on meta, radius tensor on cpu",
            lambda: bf(x.to("meta"), (1.0, torch.ones(5, 6))),
            RuntimeError,
            pre + r"expected radius_x on the device of input \(meta\), but got cpu",
        ),
        Bad(
            f,
            "complex radius tensor",
            lambda: bf(x, torch.ones(5, 6, dtype=torch.complex64)),
            RuntimeError,
            pre + r"expected radius_y to be a floating tensor, but got torch.complex64",
        ),
        Bad(
            f,
            "integer radius tensor",
            lambda: bf(x, torch.ones(5, 6, dtype=torch.int64)),
            RuntimeError,
            pre + r"expected radius_y to be a floating tensor, but got torch.int64",
        ),
        Bad(
            f,
            "unknown border",
            lambda: bf(x, 1.0, border="clamp"),
            RuntimeError,
            pre + r"border must be one of 'zeros', 'normalize', 'replicate', 'reflect', 'symmetric', 'circular' "
            r"\(or the aliases 'zero', 'wrap'\), but got 'clamp'",
        ),
        Bad(
            f,
            "table_dtype=int64",
            lambda: bf(x, 1.0, table_dtype=torch.int64),
            RuntimeError,
            pre + r"expected table_dtype None, torch.float32 or torch.float64, but got torch.int64",
        ),
        Bad(
            f,
            "table_dtype=float16",
            lambda: bf(x, 1.0, table_dtype=torch.float16),
            RuntimeError,
            pre + r"expected table_dtype None, torch.float32 or torch.float64, but got torch.float16",
        ),
        Bad(
            f,
            "value_offset given as a list",
            lambda: bf(x, 1.0, value_offset=[1.0, 2.0]),
            TypeError,
            pre + r"expected value_offset to be None, a number, 'mean' or a tensor, but got list",
        ),
        Bad(
            f,
            "unknown value_offset string",
            lambda: bf(x, 1.0, value_offset="median"),
            RuntimeError,
            pre + r"expected value_offset to be None, a number, 'mean' or a tensor, but got 'median'",
        ),
        Bad(
            f,
            "offset tensor shape (3,) not broadcastable to (1, 2, 1, 1)",
            lambda: bf(x, 1.0, value_offset=torch.ones(3)),
            RuntimeError,
            pre + r"expected offset broadcastable to input.shape\[:-2\] \+ \(1, 1\) = \[1, 2, 1, 1\], "
            r"but got shape \[3\]",
        ),
        Bad(
            f,
            "output bytes overflow int64 (expanded 2^31 x 2^31 float64 input)",
            lambda: bf(_huge(1, 1, 2**31, 2**31), 1.0),
            RuntimeError,
            r"overflow",
        ),
    ]
    o = "torch.ops.torchsat.box_filter"
    cases += [
        Bad(
            o,
            "radius_y shape (3, 1)",
            lambda: ops.box_filter(x, torch.ones(3, 1), one),
            RuntimeError,
            pre + r"expected radius_y broadcastable to the input shape \[1, 2, 5, 6\], but got shape \[3, 1\]",
        ),
        Bad(
            o,
            "radius_x shape (7,)",
            lambda: ops.box_filter(x, one, torch.ones(7)),
            RuntimeError,
            pre + r"expected radius_x broadcastable to the input shape \[1, 2, 5, 6\], but got shape \[7\]",
        ),
        Bad(
            o,
            "integer radius_y",
            lambda: ops.box_filter(x, torch.ones((), dtype=torch.int64), one),
            RuntimeError,
            pre + r"expected radius_y to be a floating tensor, but got torch.int64",
        ),
        Bad(
            o,
            "offset on another device (meta)",
            lambda: ops.box_filter(x, one, one, "zero", None, torch.zeros(1, device="meta")),
            RuntimeError,
            pre + r"expected offset on the device of input \(cpu\), but got meta",
        ),
        Bad(
            o,
            "radius_x as a number",
            lambda: ops.box_filter(x, one, 1.0),
            RuntimeError,
            r"Expected a value of type 'Tensor' for argument 'radius_x' but instead found type 'float'",
        ),
    ]
    b = "torch.ops.torchsat._box_filter_backward"
    pre_b = r"_box_filter_backward\(\): "
    mask = [True, True, True]
    cases += [
        Bad(
            b,
            "grad shape differs from input",
            lambda: ops._box_filter_backward(_r(1, 2, 5, 5), x, one, one, "zero", mask),
            RuntimeError,
            pre_b + r"expected grad of the input shape \[1, 2, 5, 6\], but got shape \[1, 2, 5, 5\]",
        ),
        Bad(
            b,
            "radius gradients asked without input",
            lambda: ops._box_filter_backward(_r(1, 2, 5, 6), None, one, one, "zero", mask),
            RuntimeError,
            pre_b + r"input is required for the radius gradients",
        ),
        Bad(
            b,
            "unknown border",
            lambda: ops._box_filter_backward(_r(1, 2, 5, 6), x, one, one, "foo", mask),
            RuntimeError,
            pre_b + r"border must be one of .*but got 'foo'",
        ),
        Bad(
            b,
            "negative radius_x",
            lambda: ops._box_filter_backward(_r(1, 2, 5, 6), x, one, -one, "zero", mask),
            RuntimeError,
            pre_b + r"expected radius_x to be finite and >= 0, but got a minimum of -1",
        ),
        Bad(
            b,
            "deriv_y of another shape",
            lambda: ops._box_filter_backward(
                _r(1, 2, 5, 6), None, one, one, "zero", mask, _r(1, 2, 5, 5), _r(1, 2, 5, 6)
            ),
            RuntimeError,
            pre_b + r"expected deriv_y of the grad shape \[1, 2, 5, 6\], but got shape \[1, 2, 5, 5\]",
        ),
        Bad(
            b,
            "radius_x gradient asked without deriv_x",
            lambda: ops._box_filter_backward(_r(1, 2, 5, 6), None, one, one, "zero", mask, _r(1, 2, 5, 6)),
            RuntimeError,
            pre_b + r"expected deriv_x for the radius_x gradient",
        ),
    ]
    d = "torch.ops.torchsat._box_filter_with_derivs"
    pre_d = r"_box_filter_with_derivs\(\): "
    cases += [
        Bad(
            d,
            "unknown border",
            lambda: ops._box_filter_with_derivs(x, one, None, "foo"),
            RuntimeError,
            pre_d + r"border must be one of .*but got 'foo'",
        ),
        Bad(
            d,
            "NaN radius_y",
            lambda: ops._box_filter_with_derivs(x, torch.tensor(float("nan")), None),
            RuntimeError,
            pre_d + r"expected radius_y to be finite and >= 0",
        ),
        Bad(
            d,
            "radius_x shape (7,)",
            lambda: ops._box_filter_with_derivs(x, one, torch.ones(7)),
            RuntimeError,
            pre_d + r"expected radius_x broadcastable to the input shape \[1, 2, 5, 6\], but got shape \[7\]",
        ),
    ]
    return cases


def _bf_edges() -> list[Edge]:
    f = "torchsat.box_filter"
    bf = torchsat.box_filter
    return [
        Edge(f, "empty batch (0, 3, 5, 5)", lambda: bf(_r(0, 3, 5, 5), 1.0), (0, 3, 5, 5), torch.float32),
        Edge(f, "H = 0", lambda: bf(_r(1, 1, 0, 5), 1.0), (1, 1, 0, 5), torch.float32),
        Edge(
            f,
            "W = 0, per-pixel radius",
            lambda: bf(_r(1, 1, 5, 0), torch.ones(5, 0)),
            (1, 1, 5, 0),
            torch.float32,
        ),
        Edge(
            f,
            "C = 0 with a (5, 5) radius",
            lambda: bf(_r(2, 0, 5, 5), torch.ones(5, 5)),
            (2, 0, 5, 5),
            torch.float32,
        ),
        Edge(f, "2-D input (5, 5)", lambda: bf(_r(5, 5), 1.0), (5, 5), torch.float32),
        Edge(f, "1 x 1 image, radius 0", lambda: bf(_r(1, 1), 0.0), (1, 1), torch.float32),
        Edge(
            f,
            "meta input (shape inference)",
            lambda: bf(_r(1, 2, 5, 6, device="meta"), 1.0),
            (1, 2, 5, 6),
            torch.float32,
        ),
        Edge(
            f,
            "expanded 70000 x 70000 float64 input (39 GB output)",
            lambda: bf(_huge(1, 1, 70000, 70000), 1.0),
            None,
            exc=RuntimeError,
            match=r"(?i)(allocate|memory)",
        ),
    ] + [
        Edge(
            f,
            f"radius 1e300 (finite, far larger than the image), border={b!r}",
            lambda b=b: bf(_r(1, 1, 6, 7, dtype=torch.float64), 1e300, border=b),
            (1, 1, 6, 7),
            torch.float64,
            check=_huge_box_check(_r(1, 1, 6, 7, dtype=torch.float64), b),
        )
        for b in ("zeros", "normalize", "replicate", "reflect", "symmetric", "circular")
    ]


# ------------------------------------------------------------------------------ box_sample
def _bs_cases() -> list[Bad]:
    tab = torchsat.sat(_r(2, 3, 6, 7))
    grid = _r(2, 4, 5, 2) * 2 - 1
    hs = torch.full((2,), 0.1)
    pre = r"box_sample\(\): "
    cases: list[Bad] = []
    for f, bs in (
        ("torchsat.box_sample", torchsat.box_sample),
        ("torch.ops.torchsat.box_sample", ops.box_sample),
        ("torch.ops.torchsat._box_sample_generic", ops._box_sample_generic),
    ):
        cases += [
            Bad(
                f,
                "3-D table",
                lambda bs=bs: bs(tab[0], grid, hs),
                RuntimeError,
                pre + r"expected table of shape \(N, C, H\+1, W\+1\), but got shape \[3, 7, 8\]",
            ),
            Bad(
                f,
                "3-D grid",
                lambda bs=bs: bs(tab, grid[0], hs),
                RuntimeError,
                pre + r"expected grid of shape \(N, Ho, Wo, 2\) or \(N, K, Ho, Wo, 2\), but got shape \[4, 5, 2\]",
            ),
            Bad(
                f,
                "grid with last dimension 3",
                lambda bs=bs: bs(tab, _r(2, 4, 5, 3), hs),
                RuntimeError,
                pre + r"expected grid of shape \(N, Ho, Wo, 2\) or \(N, K, Ho, Wo, 2\), but got shape \[2, 4, 5, 3\]",
            ),
            Bad(
                f,
                "int64 table (sat of a uint8 image)",
                lambda bs=bs: bs(torchsat.sat(_int(2, 3, 6, 7)), grid, hs),
                RuntimeError,
                pre + r"expected table of dtype torch.float32 or torch.float64, but got torch.int64 "
                r"\(build it with torchsat.sat\(x, dtype=torch.float64\)\)",
            ),
            Bad(
                f,
                "float16 table",
                lambda bs=bs: bs(tab.half(), grid, hs),
                RuntimeError,
                pre + r"expected table of dtype torch.float32 or torch.float64, but got torch.float16",
            ),
            Bad(
                f,
                "complex table",
                lambda bs=bs: bs(tab.to(torch.complex64), grid, hs),
                RuntimeError,
                pre + r"expected table of dtype torch.float32 or torch.float64, but got torch.complex64",
            ),
            Bad(
                f,
                "int64 grid",
                lambda bs=bs: bs(tab, grid.long(), hs.long()),
                RuntimeError,
                pre + r"expected grid of dtype torch.float32 or torch.float64, but got torch.int64",
            ),
            Bad(
                f,
                "complex grid",
                lambda bs=bs: bs(tab, grid.to(torch.complex64), hs),
                RuntimeError,
                pre + r"expected grid of dtype torch.float32 or torch.float64, but got torch.complex64",
            ),
            Bad(
                f,
                "half_size dtype differs from grid's",
                lambda bs=bs: bs(tab, grid, hs.double()),
                RuntimeError,
                pre + r"expected half_size of dtype torch.float32 \(the dtype of grid\), but got torch.float64",
            ),
            Bad(
                f,
                "table on another device (meta)",
                lambda bs=bs: bs(tab.to("meta"), grid, hs),
                RuntimeError,
                pre + r"expected table, grid and half_size on the same device, but got meta, cpu and cpu",
            ),
            Bad(
                f,
                "grid on another device (meta)",
                lambda bs=bs: bs(tab, grid.to("meta"), hs),
                RuntimeError,
                pre + r"expected table, grid and half_size on the same device, but got cpu, meta and cpu",
            ),
            Bad(
                f,
                "half_size on another device (meta)",
                lambda bs=bs: bs(tab, grid, hs.to("meta")),
                RuntimeError,
                pre + r"expected table, grid and half_size on the same device, but got cpu, cpu and meta",
            ),
            Bad(
                f,
                "grid batch 3, table batch 2",
                lambda bs=bs: bs(tab, _r(3, 4, 5, 2), hs),
                RuntimeError,
                pre + r"expected grid batch size 2 \(the batch size of table\) or 1, but got 3",
            ),
            Bad(
                f,
                "per-channel grid with K = 4 boxes for C = 3 channels",
                lambda bs=bs: bs(tab, _r(2, 4, 4, 5, 2), hs),
                RuntimeError,
                pre + r"expected per-channel grid \(N, K, Ho, Wo, 2\) with K a multiple of the table's C = 3 "
                r"\(K / C boxes per channel\), but got K = 4",
            ),
            Bad(
                f,
                "per-channel grid, half_size of another K",
                lambda bs=bs: bs(tab, _r(2, 6, 4, 5, 2), torch.full((2, 3, 4, 5, 2), 0.1)),
                RuntimeError,
                pre + r"expected half_size broadcastable to \(N, K, Ho, Wo, 2\) = \[2, 6, 4, 5, 2\], "
                r"but got shape \[2, 3, 4, 5, 2\]",
            ),
            Bad(
                f,
                "6-D grid",
                lambda bs=bs: bs(tab, _r(2, 1, 3, 4, 5, 2), hs),
                RuntimeError,
                pre + r"expected grid of shape \(N, Ho, Wo, 2\) or \(N, K, Ho, Wo, 2\), but got shape "
                r"\[2, 1, 3, 4, 5, 2\]",
            ),
            Bad(
                f,
                "half_size shape (3,)",
                lambda bs=bs: bs(tab, grid, torch.full((3,), 0.1)),
                RuntimeError,
                pre + r"expected half_size broadcastable to \(N, Ho, Wo, 2\) = \[2, 4, 5, 2\], "
                r"but got shape \[3\]",
            ),
            Bad(
                f,
                "half_size shape (2, 4, 5, 3)",
                lambda bs=bs: bs(tab, grid, torch.full((2, 4, 5, 3), 0.1)),
                RuntimeError,
                pre + r"expected half_size broadcastable to .*but got shape \[2, 4, 5, 3\]",
            ),
            Bad(
                f,
                "half_size with an extra dimension",
                lambda bs=bs: bs(tab, grid, torch.full((2, 2, 4, 5, 2), 0.1)),
                RuntimeError,
                pre + r"expected half_size broadcastable to .*but got shape \[2, 2, 4, 5, 2\]",
            ),
            Bad(
                f,
                "negative half_size",
                lambda bs=bs: bs(tab, grid, torch.tensor([0.1, -0.1])),
                RuntimeError,
                pre + r"expected half_size to be finite and >= 0, but got a minimum of -0.1",
            ),
            Bad(
                f,
                "NaN half_size",
                lambda bs=bs: bs(tab, grid, torch.tensor(float("nan"))),
                RuntimeError,
                pre + r"expected half_size to be finite and >= 0, but it contains NaN or Inf",
            ),
            Bad(
                f,
                "infinite half_size",
                lambda bs=bs: bs(tab, grid, torch.tensor(float("inf"))),
                RuntimeError,
                pre + r"expected half_size to be finite and >= 0, but it contains NaN or Inf",
            ),
            Bad(
                f,
                "unknown border",
                lambda bs=bs: bs(tab, grid, hs, border="clamp"),
                RuntimeError,
                pre + r"border must be one of 'zeros', 'normalize', 'replicate', 'reflect', 'symmetric', "
                r"'circular' \(or the aliases 'zero', 'wrap'\), but got 'clamp'",
            ),
            Bad(
                f,
                "table (N, C, 1, 1): the table of an empty image",
                lambda bs=bs: bs(torch.zeros(2, 3, 1, 1), grid, hs),
                RuntimeError,
                pre + r"expected table of an image with H >= 1 and W >= 1 .*but got shape \[2, 3, 1, 1\]",
            ),
            Bad(
                f,
                "table (N, C, 1, 5)",
                lambda bs=bs: bs(torch.zeros(2, 3, 1, 5), grid, hs),
                RuntimeError,
                pre + r"expected table of an image with H >= 1 and W >= 1 .*but got shape \[2, 3, 1, 5\]",
            ),
            Bad(
                f,
                "table (N, C, 0, 5): not a padded table",
                lambda bs=bs: bs(torch.zeros(2, 3, 0, 5), grid, hs),
                RuntimeError,
                pre + r"expected table of shape \(N, C, H\+1, W\+1\) with H\+1 >= 1 .*\[2, 3, 0, 5\]",
            ),
        ]
    f = "torchsat.box_sample"
    cases += [
        Bad(
            f,
            "half_size given as a string",
            lambda: torchsat.box_sample(tab, grid, "0.1"),
            TypeError,
            r"box_sample\(\): expected half_size to be a number or a tensor, but got str",
        ),
    ]
    b = "torch.ops.torchsat._box_sample_backward"
    cases += [
        Bad(
            b,
            "grad shape differs from the output",
            lambda: ops._box_sample_backward(_r(2, 3, 4, 4), tab, grid, hs, "zero", [True, True, True]),
            RuntimeError,
            r"_box_sample_backward\(\): expected grad of shape \(N, C, Ho, Wo\) = \(2, 3, 4, 5\), "
            r"but got shape \[2, 3, 4, 4\]",
        ),
        Bad(
            b,
            "grad shape differs from a per-channel output",
            lambda: ops._box_sample_backward(
                _r(2, 3, 4, 5), tab, _r(2, 6, 4, 5, 2), hs, "zero", [True, True, True]
            ),
            RuntimeError,
            r"_box_sample_backward\(\): expected grad of shape \(N, K, Ho, Wo\) = \(2, 6, 4, 5\), "
            r"but got shape \[2, 3, 4, 5\]",
        ),
        Bad(
            b,
            "unknown border",
            lambda: ops._box_sample_backward(_r(2, 3, 4, 5), tab, grid, hs, "x", [True, True, True]),
            RuntimeError,
            r"_box_sample_backward\(\): border must be one of .*but got 'x'",
        ),
    ]
    return cases


def _bs_edges() -> list[Edge]:
    image = _r(2, 3, 6, 7, dtype=torch.float64)
    tab = torchsat.sat(image)
    hs = torch.full((2,), 0.1, dtype=torch.float64)
    f = "torchsat.box_sample"
    bs = torchsat.box_sample

    def full(v: float) -> torch.Tensor:
        return torch.full((2, 1, 1, 2), v, dtype=torch.float64)

    edges = [
        Edge(f, "Ho = 0", lambda: bs(tab, _r(2, 0, 5, 2), hs.float()), (2, 3, 0, 5), torch.float64),
        Edge(
            f,
            "C = 0",
            lambda: bs(torch.zeros(2, 0, 7, 8), _r(2, 4, 5, 2), hs.float()),
            (2, 0, 4, 5),
            torch.float32,
        ),
        Edge(
            f,
            "N = 0",
            lambda: bs(torch.zeros(0, 3, 7, 8), _r(0, 4, 5, 2), hs.float()),
            (0, 3, 4, 5),
            torch.float32,
        ),
        Edge(
            f,
            "N = 0 with a (N, C, 1, 1) table",
            lambda: bs(torch.zeros(0, 3, 1, 1), _r(0, 4, 5, 2), hs.float()),
            (0, 3, 4, 5),
            torch.float32,
        ),
        Edge(
            f,
            "float64 grid with a float32 table",
            lambda: bs(tab.float(), _r(2, 4, 5, 2, dtype=torch.float64), hs),
            (2, 3, 4, 5),
            torch.float32,
        ),
        Edge(
            f,
            "all on meta (shape inference)",
            lambda: bs(tab.to("meta"), _r(2, 4, 5, 2, dtype=torch.float64, device="meta"), hs.to("meta")),
            (2, 3, 4, 5),
            torch.float64,
        ),
        Edge(
            f,
            "NaN centre: NaN (documented)",
            lambda: bs(tab, full(float("nan")), hs),
            (2, 3, 1, 1),
            torch.float64,
            check=lambda out: _assert(torch.isnan(out).all()),
            finite=False,
        ),
        Edge(
            f,
            "+Inf centre: NaN",
            lambda: bs(tab, full(float("inf")), hs, border="normalize"),
            (2, 3, 1, 1),
            torch.float64,
            check=lambda out: _assert(torch.isnan(out).all()),
            finite=False,
        ),
        Edge(
            f,
            "centre 1e18 px (far outside), replicate: the corner pixel",
            lambda: bs(tab, full(1e18), hs, border="replicate"),
            (2, 3, 1, 1),
            torch.float64,
            check=lambda out: torch.testing.assert_close(out[..., 0, 0], image[..., -1, -1]),
        ),
        Edge(
            f,
            "centre 1e12 px (far outside), replicate: the corner pixel",
            lambda: bs(tab, full(1e12), hs, border="replicate"),
            (2, 3, 1, 1),
            torch.float64,
            check=lambda out: torch.testing.assert_close(out[..., 0, 0], image[..., -1, -1]),
        ),
        Edge(
            f,
            "half_size 1e300 (finite, far larger than the image), zero",
            lambda: bs(tab, full(0.0), torch.tensor(1e300, dtype=torch.float64)),
            (2, 3, 1, 1),
            torch.float64,
            check=_huge_box_check(image, "zero"),
        ),
        Edge(
            f,
            "expanded 70001 x 70001 float64 table (39 GB)",
            lambda: bs(_huge(1, 1, 70001, 70001), full(0.0)[:1], hs),
            None,
            exc=RuntimeError,
            match=r"(?i)(allocate|memory)",
        ),
        Edge(
            f,
            "expanded grid of 70000 x 70000 boxes (39 GB output)",
            lambda: bs(tab[:1], _huge(1, 70000, 70000, 2), hs),
            None,
            exc=RuntimeError,
            match=r"(?i)(allocate|memory)",
        ),
    ]
    edges += [
        Edge(
            f,
            f"half_size 1e300, border={b!r}",
            lambda b=b: bs(tab, full(0.0), torch.tensor(1e300, dtype=torch.float64), border=b),
            (2, 3, 1, 1),
            torch.float64,
            check=_huge_box_check(image, b),
        )
        for b in ("normalize", "replicate", "reflect", "symmetric", "circular")
    ]
    return edges


# ------------------------------------------------------------------------------ envmap
def _envmap_inputs() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    from torchsat import envmap

    env = _r(1, 3, 16, 32)
    faces = envmap.equirect_to_paraboloid(env, 8)
    d = torch.nn.functional.normalize(_r(1, 5, 3) - 0.5, dim=-1)
    return env, faces, d


def _envmap_cases() -> list[Bad]:
    from torchsat import envmap as E

    env, faces, d = _envmap_inputs()
    g = "torchsat.envmap.glossy_lookup"
    mip = "torchsat.envmap.mipmap_glossy_lookup"
    cases: list[Bad] = []
    for name, fn in ((g, E.glossy_lookup), (mip, E.mipmap_glossy_lookup)):
        pre = re.escape(f"{name.rsplit('.', 1)[1]}(): ")
        cases += [
            Bad(
                name,
                "4-D faces",
                lambda fn=fn: fn(faces[0], d, 10.0),
                RuntimeError,
                pre + r"expected faces of shape \(N, 2, C, S, S\), but got \[2, 3, 8, 8\]",
            ),
            Bad(
                name,
                "non-square faces",
                lambda fn=fn: fn(faces[..., :7], d, 10.0),
                RuntimeError,
                pre + r"expected faces of shape \(N, 2, C, S, S\), but got \[1, 2, 3, 8, 7\]",
            ),
            Bad(
                name,
                "three faces",
                lambda fn=fn: fn(torch.cat([faces, faces[:, :1]], 1), d, 10.0),
                RuntimeError,
                pre + r"expected faces of shape \(N, 2, C, S, S\), but got \[1, 3, 3, 8, 8\]",
            ),
            Bad(
                name,
                "int64 faces",
                lambda fn=fn: fn(faces.long(), d, 10.0),
                RuntimeError,
                pre + r"expected faces to be a floating tensor, but got torch.int64",
            ),
            Bad(
                name,
                "complex faces",
                lambda fn=fn: fn(faces.to(torch.complex64), d, 10.0),
                RuntimeError,
                pre + r"expected faces to be a floating tensor, but got torch.complex64",
            ),
            Bad(
                name,
                "faces with S = 0",
                lambda fn=fn: fn(faces[..., :0, :0], d, 10.0),
                RuntimeError,
                pre + r"expected faces of shape \(N, 2, C, S, S\) with C >= 1 and S >= 1, but got \[1, 2, 3, 0, 0\]",
            ),
            Bad(
                name,
                "directions (..., 2)",
                lambda fn=fn: fn(faces, d[..., :2], 10.0),
                RuntimeError,
                pre + r"expected directions of shape \(N, \.\.\., 3\), but got \[1, 5, 2\]",
            ),
            Bad(
                name,
                "directions batch 2, faces batch 1",
                lambda fn=fn: fn(faces, _r(2, 5, 3), 10.0),
                RuntimeError,
                pre + r"expected directions of shape \(N, \.\.\., 3\) with N = 1 .*but got \[2, 5, 3\]",
            ),
            Bad(
                name,
                "int64 directions",
                lambda fn=fn: fn(faces, torch.ones(1, 5, 3, dtype=torch.int64), 10.0),
                RuntimeError,
                pre + r"expected directions to be a floating tensor, but got torch.int64",
            ),
            Bad(
                name,
                "negative exponent",
                lambda fn=fn: fn(faces, d, -1.0),
                RuntimeError,
                pre + r"expected exponent to be >= 0 and not NaN everywhere, but got -1.0",
            ),
            Bad(
                name,
                "NaN exponent",
                lambda fn=fn: fn(faces, d, float("nan")),
                RuntimeError,
                pre + r"expected exponent to be >= 0 and not NaN everywhere, but got nan",
            ),
            Bad(
                name,
                "exponent shape (3,) not broadcastable to (1, 5)",
                lambda fn=fn: fn(faces, d, torch.ones(3)),
                RuntimeError,
                pre + r"expected exponent broadcastable to the direction shape \[1, 5\], but got shape \[3\]",
            ),
            Bad(
                name,
                "negative margin",
                lambda fn=fn: fn(faces, d, 10.0, margin=-0.1),
                RuntimeError,
                pre + r"expected margin to be a finite number >= 0, but got -0.1",
            ),
            Bad(
                name,
                "NaN margin",
                lambda fn=fn: fn(faces, d, 10.0, margin=float("nan")),
                RuntimeError,
                pre + r"expected margin to be a finite number >= 0, but got nan",
            ),
        ]
    cases += [
        Bad(
            g,
            "directions on another device (meta)",
            lambda: E.glossy_lookup(faces, d.to("meta"), 10.0),
            RuntimeError,
            r"glossy_lookup\(\): expected directions on the device of faces \(cpu\), but got meta",
        ),
        Bad(
            g,
            "faces on another device (meta)",
            lambda: E.glossy_lookup(faces.to("meta"), d, 10.0),
            RuntimeError,
            r"glossy_lookup\(\): expected directions on the device of faces \(meta\), but got cpu",
        ),
        Bad(
            mip,
            "directions on another device (meta)",
            lambda: E.mipmap_glossy_lookup(faces, d.to("meta"), 10.0),
            RuntimeError,
            r"mipmap_glossy_lookup\(\): expected directions on the device of faces \(cpu\), but got meta",
        ),
        Bad(
            g,
            "NaN directions",
            lambda: E.glossy_lookup(faces, torch.full((1, 5, 3), float("nan")), 10.0),
            RuntimeError,
            r"glossy_lookup\(\): expected directions to be finite, but it contains NaN or Inf \(in 5 of the 5 "
            r"directions of "
            r"shape \[1, 5, 3\]\)",
        ),
        Bad(
            g,
            "one infinite direction",
            lambda: E.glossy_lookup(faces, torch.cat([d[:, :4], torch.full((1, 1, 3), float("inf"))], 1), 10.0),
            RuntimeError,
            r"glossy_lookup\(\): expected directions to be finite, but it contains NaN or Inf \(in 1 of the 5 "
            r"directions",
        ),
        Bad(
            g,
            "exponent given as a string",
            lambda: E.glossy_lookup(faces, d, "10"),
            TypeError,
            r"glossy_lookup\(\): expected exponent to be a number or a tensor, but got str '10'",
        ),
        Bad(
            g,
            "complex exponent tensor",
            lambda: E.glossy_lookup(faces, d, torch.ones(1, 5, dtype=torch.complex64)),
            RuntimeError,
            r"glossy_lookup\(\): expected exponent to be a real tensor, but got torch.complex64",
        ),
    ]
    e2p = "torchsat.envmap.equirect_to_paraboloid"
    cases += [
        Bad(
            e2p,
            "3-D equirect",
            lambda: E.equirect_to_paraboloid(env[0], 8),
            RuntimeError,
            r"equirect_to_paraboloid\(\): expected equirect of shape \(N, C, H, 2H\) with H >= 1, but got \[3, 16, "
            r"32\]",
        ),
        Bad(
            e2p,
            "equirect width != 2 x height",
            lambda: E.equirect_to_paraboloid(env[..., :30], 8),
            RuntimeError,
            r"equirect_to_paraboloid\(\): expected equirect of shape \(N, C, H, 2H\) with H >= 1, but got \[1, 3, 16, "
            r"30\]",
        ),
        Bad(
            e2p,
            "equirect with H = 0",
            lambda: E.equirect_to_paraboloid(env[..., :0, :0], 8),
            RuntimeError,
            r"equirect_to_paraboloid\(\): expected equirect of shape \(N, C, H, 2H\) with H >= 1, but got \[1, 3, 0, "
            r"0\]",
        ),
        Bad(
            e2p,
            "int64 equirect",
            lambda: E.equirect_to_paraboloid(env.long(), 8),
            RuntimeError,
            r"equirect_to_paraboloid\(\): expected equirect to be a floating tensor, but got torch.int64",
        ),
        Bad(
            e2p,
            "size 0",
            lambda: E.equirect_to_paraboloid(env, 0),
            RuntimeError,
            r"equirect_to_paraboloid\(\): expected size to be a positive integer, but got 0",
        ),
        Bad(
            e2p,
            "size 8.5",
            lambda: E.equirect_to_paraboloid(env, 8.5),
            RuntimeError,
            r"equirect_to_paraboloid\(\): expected size to be a positive integer, but got 8.5",
        ),
        Bad(
            e2p,
            "supersample 0",
            lambda: E.equirect_to_paraboloid(env, 8, supersample=0),
            RuntimeError,
            r"equirect_to_paraboloid\(\): expected supersample to be a positive integer, but got 0",
        ),
        Bad(
            "torchsat.envmap.paraboloid_to_equirect",
            "height 0",
            lambda: E.paraboloid_to_equirect(faces, 0),
            RuntimeError,
            r"paraboloid_to_equirect\(\): expected height to be a positive integer, but got 0",
        ),
        Bad(
            "torchsat.envmap.paraboloid_to_equirect",
            "4-D faces",
            lambda: E.paraboloid_to_equirect(faces[0], 8),
            RuntimeError,
            r"paraboloid_to_equirect\(\): expected faces of shape \(N, 2, C, S, S\), but got \[2, 3, 8, 8\]",
        ),
        Bad(
            "torchsat.envmap.sample_equirect",
            "directions without a batch dimension",
            lambda: E.sample_equirect(env, _r(5, 3)),
            RuntimeError,
            r"sample_equirect\(\): expected directions of shape \(N, \.\.\., 3\) with N = 1 .*but got \[5, 3\]",
        ),
        Bad(
            "torchsat.envmap.direction_to_paraboloid",
            "directions (5, 2)",
            lambda: E.direction_to_paraboloid(_r(5, 2)),
            RuntimeError,
            r"direction_to_paraboloid\(\): expected directions of shape \(\.\.\., 3\), but got \[5, 2\]",
        ),
        Bad(
            "torchsat.envmap.paraboloid_to_direction",
            "uv (5, 3)",
            lambda: E.paraboloid_to_direction(_r(5, 3), 0),
            RuntimeError,
            r"paraboloid_to_direction\(\): expected uv of shape \(\.\.\., 2\), but got \[5, 3\]",
        ),
        Bad(
            "torchsat.envmap.paraboloid_to_direction",
            "face 2",
            lambda: E.paraboloid_to_direction(_r(5, 2), 2),
            RuntimeError,
            r"paraboloid_to_direction\(\): expected face to be 0 \(front, z >= 0\) or 1 \(back, z < 0\) everywhere, "
            r"but got 2",
        ),
        Bad(
            "torchsat.envmap.roughness_to_exponent",
            "unknown model",
            lambda: E.roughness_to_exponent(0.5, "foo"),
            RuntimeError,
            r"roughness_to_exponent\(\): expected model to be one of 'beckmann', 'ggx', but got 'foo'",
        ),
        Bad(
            "torchsat.envmap.roughness_to_exponent",
            "negative roughness",
            lambda: E.roughness_to_exponent(-0.5),
            RuntimeError,
            r"roughness_to_exponent\(\): expected roughness to be > 0 everywhere, but got -0.5",
        ),
        Bad(
            "torchsat.envmap.roughness_to_exponent",
            "roughness given as a string",
            lambda: E.roughness_to_exponent("0.5"),
            TypeError,
            r"roughness_to_exponent\(\): expected roughness to be a real number or tensor, but got str '0.5'",
        ),
        Bad(
            "torchsat.envmap.reflect",
            "view (5, 2)",
            lambda: E.reflect(_r(5, 2), _r(5, 3)),
            RuntimeError,
            r"reflect\(\): expected view of shape \(\.\.\., 3\), but got \[5, 2\]",
        ),
        Bad(
            "torchsat.envmap.reflect",
            "view and normal shapes that do not broadcast",
            lambda: E.reflect(_r(5, 3), _r(4, 3)),
            RuntimeError,
            r"reflect\(\): expected view and normal of broadcastable shapes, but got \[5, 3\] and \[4, 3\]",
        ),
        Bad(
            "torchsat.envmap.render_glossy",
            "normals (..., 2)",
            lambda: E.render_glossy(faces, _r(1, 4, 4, 2), _r(1, 4, 4, 3), 10.0),
            RuntimeError,
            r"render_glossy\(\): expected normals of shape \(\.\.\., 3\), but got \[1, 4, 4, 2\]",
        ),
        Bad(
            "torchsat.envmap.render_glossy",
            "view_dirs (3, 3) that do not broadcast to normals",
            lambda: E.render_glossy(faces, _r(1, 4, 4, 3), _r(3, 3), 10.0),
            RuntimeError,
            r"render_glossy\(\): expected view_dirs broadcastable to the shape of normals \[1, 4, 4, 3\], but got "
            r"shape \[3, 3\]",
        ),
        Bad(
            "torchsat.envmap.render_glossy",
            "NaN normals",
            lambda: E.render_glossy(faces, torch.full((1, 4, 4, 3), float("nan")), _r(1, 4, 4, 3), 10.0),
            RuntimeError,
            r"render_glossy\(\): expected normals to be finite, but it contains NaN or Inf \(in 16 of the 16 "
            r"directions",
        ),
        Bad(
            "torchsat.envmap.brute_force_glossy",
            "int64 equirect",
            lambda: E.brute_force_glossy(env.long(), d, 10.0),
            RuntimeError,
            r"brute_force_glossy\(\): expected equirect to be a floating tensor, but got torch.int64",
        ),
        Bad(
            "torchsat.envmap.lobe_half_angle",
            "negative exponent",
            lambda: E.lobe_half_angle(-1.0),
            RuntimeError,
            r"lobe_half_angle\(\): expected exponent to be >= 0 and not NaN everywhere, but got -1.0",
        ),
        Bad(
            "torchsat.envmap.lobe_half_angle",
            "exponent given as a string",
            lambda: E.lobe_half_angle("1"),
            TypeError,
            r"lobe_half_angle\(\): expected exponent to be a number or a tensor, but got str '1'",
        ),
        Bad(
            "torchsat.envmap.face_texel_solid_angle",
            "size 0",
            lambda: E.face_texel_solid_angle(0),
            RuntimeError,
            r"face_texel_solid_angle\(\): expected size to be a positive integer, but got 0",
        ),
        Bad(
            "torchsat.envmap.equirect_directions",
            "height 0",
            lambda: E.equirect_directions(0),
            RuntimeError,
            r"equirect_directions\(\): expected height to be a positive integer, but got 0",
        ),
    ]
    return cases


def _envmap_edges() -> list[Edge]:
    from torchsat import envmap as E

    env, faces, d = _envmap_inputs()
    g = "torchsat.envmap.glossy_lookup"
    return [
        Edge(
            g,
            "no directions (1, 0, 3)",
            lambda: E.glossy_lookup(faces, torch.zeros(1, 0, 3), 10.0),
            (1, 3, 0),
            torch.float32,
        ),
        Edge(
            g,
            "zero-length directions",
            lambda: E.glossy_lookup(faces, torch.zeros(1, 5, 3), 10.0),
            (1, 3, 5),
            torch.float32,
        ),
        Edge(g, "exponent +Inf (a mirror)", lambda: E.glossy_lookup(faces, d, float("inf")), (1, 3, 5), torch.float32),
        Edge(
            "torchsat.envmap.equirect_to_paraboloid",
            "empty batch",
            lambda: E.equirect_to_paraboloid(env[:0], 8),
            (0, 2, 3, 8, 8),
            torch.float32,
        ),
    ]


class _GenericOps:
    """``torch.ops.torchsat`` with each operator that has a device-generic twin replaced by the twin."""

    def __getattr__(self, name: str) -> Any:
        twin = generic_name(name)
        return getattr(torch.ops.torchsat, twin if hasattr(torch.ops.torchsat, twin) else name)


def _generic_twins(cases: list[Bad]) -> list[Bad]:
    """The ``torch.ops.torchsat.<op>(...)`` rows again, run through ``_<op>_generic`` (same errors)."""
    twins = []
    for case in cases:
        op = case.func.removeprefix("torch.ops.torchsat.")
        if op == case.func or not hasattr(torch.ops.torchsat, generic_name(op)) or op.endswith("_generic"):
            continue

        def call(case: Bad = case) -> Any:
            global ops
            saved, ops = ops, _GenericOps()
            try:
                return case.call()
            finally:
                ops = saved

        twins.append(dataclasses.replace(case, func=f"torch.ops.torchsat.{generic_name(op)}", call=call))
    return twins


_BF_CASES = _bf_cases()
BAD: list[Bad] = _sat_cases() + _BF_CASES + _generic_twins(_BF_CASES) + _bs_cases() + _envmap_cases()
EDGE: list[Edge] = _sat_edges() + _bf_edges() + _bs_edges() + _envmap_edges()


def _id(case: Bad | Edge) -> str:
    return f"{case.func}: {case.what}"


def _run(call: Callable[[], Any]) -> Any:
    with address_space_limit(HEADROOM):
        return call()


def _params(cases: list[Bad] | list[Edge]) -> list[Any]:
    return [
        pytest.param(c, id=_id(c), marks=pytest.mark.xfail(strict=True, reason=c.known_bug) if c.known_bug else ())
        for c in cases
    ]


@pytest.mark.parametrize("case", _params(BAD))
def test_bad_input(case: Bad) -> None:
    with pytest.raises(case.exc, match=re.compile(case.match, re.DOTALL)):
        _run(case.call)


@pytest.mark.parametrize("case", _params(EDGE))
def test_edge_input(case: Edge) -> None:
    if case.shape is None:
        assert case.exc is not None
        with pytest.raises(case.exc, match=re.compile(case.match, re.DOTALL)):
            _run(case.call)
        return
    out = _run(case.call)
    assert tuple(out.shape) == case.shape
    if case.dtype is not None:
        assert out.dtype == case.dtype
    if case.finite and out.device.type != "meta" and out.numel() > 0:
        assert torch.isfinite(out.double()).all()
    if case.check is not None:
        case.check(out)


def _message(call: Callable[[], Any]) -> tuple[str, str]:
    try:
        out = _run(call)
    except Exception as exc:  # noqa: BLE001 - the table records whatever came
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        first = re.sub(r"\s+", " ", first)
        if len(first) > 150:
            first = first[:147] + "..."
        return type(exc).__name__, first
    note = ""
    if out.device.type != "meta" and out.numel() > 0 and out.is_floating_point():
        if torch.isnan(out).all():
            note = ", all NaN"
        elif not torch.isfinite(out).all():
            note = ", contains NaN/Inf"
    return "works", f"shape {tuple(out.shape)}, {out.dtype}{note}".replace("torch.", "")


def markdown() -> str:
    """The docs/errors.md table, generated by running every case."""
    lines = [
        "# Errors: what bad input gives",
        "",
        "Generated by `tests/test_errors.py` (run it as a script to regenerate; the test",
        "`test_docs_table_is_current` checks that this file matches). Every row is tested: bad",
        "inputs raise a Python exception whose message names the argument, what was expected and",
        "what came; unusual valid inputs work, or fail with an allocation error when the result",
        "cannot fit in memory. No input crashes the interpreter.",
        "",
    ]

    def cell(s: str) -> str:
        return s.replace("|", "\\|")

    for title, rows in (("Bad inputs", BAD), ("Edge cases", EDGE)):
        lines += [
            f"## {title}",
            "",
            "| Function | Input | Result | Message (first line) |",
            "|---|---|---|---|",
        ]
        for case in rows:
            kind, msg = _message(case.call)
            if case.known_bug:
                kind += f" (**known bug**, xfail: {case.known_bug})"
            lines.append(f"| `{case.func}` | {cell(case.what)} | {cell(kind)} | {cell(msg)} |")
        lines.append("")
    return "\n".join(lines)


def test_docs_table_is_current() -> None:
    assert DOCS.exists(), f"{DOCS} is missing: run `python tests/test_errors.py > docs/errors.md`"
    assert DOCS.read_text() == markdown() + "\n", (
        f"{DOCS} is stale: regenerate it with `python tests/test_errors.py > docs/errors.md`"
    )


if __name__ == "__main__":
    print(markdown())
