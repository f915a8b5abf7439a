"""Helpers shared by the test modules (``from _util import ...``; pytest puts ``tests/`` on the path)."""

from __future__ import annotations

import contextlib
import resource
from collections.abc import Iterator

import torch
from torch.autograd import gradgradcheck
from torch.utils._python_dispatch import TorchDispatchMode

import torchsat
from torchsat import _C

#: (rtol, atol) for comparing an op's output with the float64 reference, per input dtype.
#: Integer inputs are exact (int64 accumulation). float16/bfloat16 entries cover the rounding of
#: the *input* values only (the reference sees the same rounded values); outputs of box_filter in
#: half precision are rounded once more on the way out.
TOLERANCES: dict[torch.dtype, tuple[float, float]] = {
    torch.float64: (1e-12, 1e-12),
    torch.float32: (1e-5, 1e-5),
    torch.float16: (2e-3, 2e-3),
    torch.bfloat16: (1.6e-2, 1.6e-2),
    torch.uint8: (0.0, 0.0),
    torch.int8: (0.0, 0.0),
    torch.int16: (0.0, 0.0),
    torch.int32: (0.0, 0.0),
    torch.int64: (0.0, 0.0),
    torch.bool: (0.0, 0.0),
}


@contextlib.contextmanager
def local_tables(enabled: bool) -> Iterator[None]:
    """Run the body with box_filter's strip-local tables enabled or disabled; restore the previous setting."""
    prev = _C.set_local_tables(enabled)
    try:
        yield
    finally:
        _C.set_local_tables(prev)


#: Every SIMD level torchsat knows, lowest first.
SIMD_LEVELS = ("scalar", "avx2", "avx512f")
#: The levels this machine may run: up to the CPU's best, or to TORCHSAT_SIMD where that caps it.
SIMD_SUPPORTED = SIMD_LEVELS[: SIMD_LEVELS.index(_C.build_config()["simd_supported"]) + 1]


def assert_deterministic(run) -> None:
    """``run()`` (a tuple of tensors) twice with 2 threads gives bitwise the same tensors, and with
    1 thread the same first tensor (the forward result). Use with the ``restore_threads`` fixture."""
    torch.set_num_threads(2)
    a, b = run(), run()
    for u, v in zip(a, b):
        assert torch.equal(u, v)
    torch.set_num_threads(1)
    assert torch.equal(a[0], run()[0])


def assert_box_sample_deterministic(
    table: torch.Tensor, grid: torch.Tensor, half: torch.Tensor, grad: torch.Tensor, border: str
) -> None:
    """``box_sample`` and its three gradients (``table``, ``grid``, ``half`` require grad, ``grad``
    is the output gradient) pass :func:`assert_deterministic`."""

    def run() -> tuple[torch.Tensor, ...]:
        out = torchsat.box_sample(table, grid, half, border=border)
        return (out, *torch.autograd.grad((out * grad).sum(), (table, grid, half)))

    assert_deterministic(run)


def assert_box_sample_table_twice_differentiable(
    x: torch.Tensor, grid: torch.Tensor, half: torch.Tensor, border: str
) -> None:
    """gradgradcheck of ``box_sample`` in the table of the float64 image ``x``, and in ``x`` through ``sat``."""
    table = torchsat.sat(x.detach()).requires_grad_()
    assert gradgradcheck(lambda t: torchsat.box_sample(t, grid, half, border=border), (table,))
    x = x.detach().requires_grad_()
    assert gradgradcheck(lambda a: torchsat.box_sample(torchsat.sat(a), grid, half, border=border), (x,))


def assert_box_sample_compiles(x: torch.Tensor, grid: torch.Tensor, half: torch.Tensor, border: str) -> None:
    """``box_sample`` of ``sat`` under ``torch.compile(fullgraph=True)`` gives eager's values and gradients.

    ``x``, ``grid`` and ``half`` require grad; the compiled function wraps each in a pointwise op.
    """
    torch._dynamo.reset()

    def f(x: torch.Tensor, grid: torch.Tensor, half: torch.Tensor) -> torch.Tensor:
        return torchsat.box_sample(torchsat.sat(x * 2.0), grid.clamp(-1.2, 1.2), half * 1.5, border=border)

    # aot_eager: capture, fake kernels and AOT autograd; Inductor runs every op in test_nn/test_func
    out, ref = torch.compile(f, fullgraph=True, backend="aot_eager")(x, grid, half), f(x, grid, half)
    torch.testing.assert_close(out, ref)
    for a, b in zip(torch.autograd.grad(out.sum(), (x, grid, half)), torch.autograd.grad(ref.sum(), (x, grid, half))):
        torch.testing.assert_close(a, b)


def opcheck_box_sample_backward(
    grad: torch.Tensor, table: torch.Tensor, grid: torch.Tensor, half: torch.Tensor, border: str
) -> None:
    """``opcheck`` of ``_box_sample_backward`` for the output masks a backward asks for, one input or several."""
    op = torch.ops.torchsat._box_sample_backward.default
    for mask in ([True, False, False], [False, True, True], [False, False, True]):
        torch.library.opcheck(op, (grad, table.detach(), grid.detach(), half.detach(), border, mask))


def opcheck_samples(op: torch._ops.OpOverload, samples) -> None:
    """``torch.library.opcheck`` of ``op`` on each ``(args, kwargs)`` of ``samples``."""
    for args, kwargs in samples:
        torch.library.opcheck(op, args, kwargs)


def capture_calls(target: torch._ops.OpOverload, fn) -> list:
    """Run ``fn()`` and record (args, kwargs) of every call of ``target`` (e.g. inside a backward)."""
    seen: list = []

    class Capture(TorchDispatchMode):
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            kwargs = kwargs or {}
            if func is target:
                seen.append((tuple(a.detach().clone() if isinstance(a, torch.Tensor) else a for a in args), kwargs))
            return func(*args, **kwargs)

    with Capture():
        fn()
    return seen


GiB = 1 << 30


def _vm_size() -> int:
    """Current virtual memory size of this process in bytes (VmSize in /proc/self/status)."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmSize:"):
                return int(line.split()[1]) * 1024
    raise RuntimeError("VmSize not found in /proc/self/status")


@contextlib.contextmanager
def address_space_limit(extra_bytes: int) -> Iterator[None]:
    """Limit the address space to its current size plus ``extra_bytes`` inside the block.

    Allocations beyond the limit fail (torch raises ``RuntimeError: ... not enough memory``)
    instead of succeeding lazily and being OOM-killed when touched. Works under ASan too (the
    limit is relative to the current size, which includes ASan's shadow reservations).

    Args:
        extra_bytes: headroom above the current virtual size.

    Example:
        >>> with address_space_limit(1 << 30):
        ...     _ = torch.empty(1 << 20)
    """
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    limit = _vm_size() + extra_bytes
    if hard != resource.RLIM_INFINITY:
        limit = min(limit, hard)
    resource.setrlimit(resource.RLIMIT_AS, (limit, hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_AS, (soft, hard))
