"""Argument checks of the public API: each rule once, in the operators' wording.

A failed check says ``"<fn>(): expected <name> to be <what>, but got <what came>"``, the wording of
the C++ operators' ``TORCH_CHECK`` messages, so that a mistake reads the same whether Python or C++
catches it; ``fn`` is the function or module the user called. The error type follows the kind of
mistake: ``TypeError`` for an argument of the wrong Python type (a string where a number goes),
``RuntimeError`` for a wrong value, shape or dtype (what the operators raise for those).
"""

from __future__ import annotations

import math
from typing import NoReturn

import torch
from torch import Tensor

#: The border modes, in PyTorch's names (``F.pad`` / ``grid_sample``).
BORDERS: tuple[str, ...] = ("zeros", "normalize", "replicate", "reflect", "symmetric", "circular")

#: Other accepted names: torchsat's earlier names of two modes (same meaning).
BORDER_ALIASES = {"zero": "zeros", "wrap": "circular"}

#: The algorithms of :func:`torchsat.sat`.
ALGORITHMS: tuple[str, ...] = ("auto", "doubling")


def fail(fn: str, message: str) -> NoReturn:
    """Raise the error of a failed check: ``RuntimeError("<fn>(): <message>")``."""
    raise RuntimeError(f"{fn}(): {message}")


def fail_type(fn: str, message: str) -> NoReturn:
    """Raise the error of an argument of the wrong Python type: ``TypeError("<fn>(): <message>")``."""
    raise TypeError(f"{fn}(): {message}")


def algorithm(value: str, fn: str) -> str:
    """One of the table algorithms, ``"auto"`` or ``"doubling"``, returned as is."""
    if value not in ALGORITHMS:
        fail(fn, f"algorithm must be 'auto' or 'doubling', but got '{value}'")
    return value


def border(value: str, fn: str) -> str:
    """The canonical name of a border mode (an alias resolved); the C++ ``parse_border`` rule and wording."""
    if value in BORDERS:
        return value
    if value in BORDER_ALIASES:
        return BORDER_ALIASES[value]
    fail(
        fn,
        "border must be one of 'zeros', 'normalize', 'replicate', 'reflect', 'symmetric', 'circular' "
        f"(or the aliases 'zero', 'wrap'), but got '{value}'",
    )


def image(x: object, name: str, fn: str) -> Tensor:
    """A floating ``(N, C, H, W)`` tensor, returned as is."""
    if not isinstance(x, Tensor) or x.dim() != 4:
        got = list(x.shape) if isinstance(x, Tensor) else type(x).__name__
        fail(fn, f"expected {name} of shape (N, C, H, W), but got {got}")
    if not x.dtype.is_floating_point:
        fail(fn, f"expected {name} to be floating, but got {x.dtype}")
    return x


def number(value: object, name: str, fn: str, *, positive: bool = False) -> float:
    """A finite Python number, ``>= 0`` (or ``> 0`` with ``positive``), returned as a float."""
    bound = "> 0" if positive else ">= 0"
    if (
        isinstance(value, bool)
        or not isinstance(value, (int, float))
        or not math.isfinite(value)
        or value < 0
        or (positive and value == 0)
    ):
        fail(fn, f"expected {name} to be a finite number {bound}, but got {value!r}")
    return float(value)


def count(value: object, name: str, fn: str, *, what: str = "an int") -> int:
    """A Python int ``>= 1`` (not a bool), returned as is."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        fail(fn, f"expected {name} to be {what} >= 1, but got {value!r}")
    return value


def choice(value: object, choices, name: str, fn: str) -> None:
    """One of ``choices`` (strings, numbers or None), as ``value in choices`` says."""
    if value not in tuple(choices):
        listed = ", ".join(repr(c) for c in choices)
        fail(fn, f"expected {name} to be one of {listed}, but got {value!r}")


def tensor(x: object, name: str, fn: str) -> Tensor:
    """A ``torch.Tensor`` (``TypeError`` otherwise), returned as is."""
    if not isinstance(x, Tensor):
        fail_type(fn, f"expected {name} to be a torch.Tensor, but got {type(x).__name__}")
    return x


def floating(x: object, name: str, fn: str) -> Tensor:
    """A floating tensor of any shape, returned as is."""
    tensor(x, name, fn)
    if not x.dtype.is_floating_point:
        fail(fn, f"expected {name} to be a floating tensor, but got {x.dtype}")
    return x


def same_device(x: Tensor, name: str, like: Tensor, like_name: str, fn: str) -> None:
    """``x`` on the device of ``like`` (the operators' wording)."""
    if x.device != like.device:
        fail(fn, f"expected {name} on the device of {like_name} ({like.device}), but got {x.device}")


def whole(value: object, name: str, fn: str) -> int:
    """A whole number ``>= 1`` (an int, or a float of integral value), returned as an int."""
    try:
        v = int(value)  # type: ignore[call-overload]
    except (ValueError, OverflowError):  # NaN, Inf
        v = None
    except TypeError:
        fail_type(fn, f"expected {name} to be a positive integer, but got {type(value).__name__}")
    if isinstance(value, (str, bytes)):
        fail_type(fn, f"expected {name} to be a positive integer, but got {type(value).__name__}")
    if v is None or v != value or v < 1:
        fail(fn, f"expected {name} to be a positive integer, but got {value!r}")
    return v


def finite(x: Tensor, name: str, fn: str) -> None:
    """No NaN or Inf in ``x`` (read without recording autograd)."""
    if not bool(torch.isfinite(x.detach()).all()):
        fail(fn, f"expected {name} to be finite, but it contains NaN or Inf")
