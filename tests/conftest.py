"""Shared pytest fixtures and hypothesis profiles for the torchsat test suite.

Hypothesis profiles: "ci" (derandomised, moderate example count, no deadline; the default) and
"dev" (more examples). Select one with the environment variable ``HYPOTHESIS_PROFILE``.
"""

from __future__ import annotations

import os
import sys
import zlib
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch
from hypothesis import HealthCheck, settings
from torch.utils._python_dispatch import TorchDispatchMode

from torchsat import _C

# Make ``import reference`` work from every test module, whatever the rootdir/import mode.
sys.path.insert(0, str(Path(__file__).resolve().parent))

settings.register_profile(
    "ci",
    derandomize=True,
    max_examples=40,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
    print_blob=True,
)
settings.register_profile(
    "dev",
    max_examples=300,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
    print_blob=True,
)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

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


#: Every SIMD level torchsat knows, lowest first.
SIMD_LEVELS = ("scalar", "avx2", "avx512f")
#: The levels this machine may run: up to the CPU's best, or to TORCHSAT_SIMD where that caps it.
SIMD_SUPPORTED = SIMD_LEVELS[: SIMD_LEVELS.index(_C.build_config()["simd_supported"]) + 1]


@pytest.fixture(params=SIMD_LEVELS)
def simd_level(request: pytest.FixtureRequest) -> Iterator[str]:
    """Run the test once per SIMD level, forced with ``set_simd``; skipped where the CPU lacks it."""
    level = request.param
    if level not in SIMD_SUPPORTED:
        pytest.skip(f"CPU lacks {level} (supports up to {SIMD_SUPPORTED[-1]})")
    previous = _C.set_simd(level)
    try:
        yield level
    finally:
        _C.set_simd(previous)


@pytest.fixture
def tolerances() -> dict[torch.dtype, tuple[float, float]]:
    """The per-dtype (rtol, atol) table :data:`TOLERANCES`."""
    return TOLERANCES


@pytest.fixture
def gen(request: pytest.FixtureRequest) -> torch.Generator:
    """A CPU ``torch.Generator`` seeded from the test's node id (stable, different per test)."""
    g = torch.Generator()
    g.manual_seed(zlib.crc32(request.node.nodeid.encode()))
    return g


@pytest.fixture
def restore_threads() -> Iterator[None]:
    """Restore ``torch.get_num_threads()`` after a test that changes it."""
    n = torch.get_num_threads()
    try:
        yield
    finally:
        torch.set_num_threads(n)


def assert_deterministic(run) -> None:
    """``run()`` (a tuple of tensors) twice with 2 threads gives bitwise the same tensors, and with
    1 thread the same first tensor (the forward result). Use with the ``restore_threads`` fixture."""
    torch.set_num_threads(2)
    a, b = run(), run()
    for u, v in zip(a, b):
        assert torch.equal(u, v)
    torch.set_num_threads(1)
    assert torch.equal(a[0], run()[0])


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
