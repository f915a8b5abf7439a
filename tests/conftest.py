"""Shared pytest fixtures and hypothesis profiles for the torchsat test suite.

Hypothesis profiles: "ci" (derandomised, moderate example count, no deadline; the default) and
"dev" (more examples). Select one with the environment variable ``HYPOTHESIS_PROFILE``.
"""

from __future__ import annotations

import os
import zlib
from collections.abc import Iterator

import pytest
import torch
from _util import SIMD_LEVELS, SIMD_SUPPORTED, TOLERANCES
from hypothesis import HealthCheck, settings

from torchsat import _C

# Inductor's on-disk graph cache is shared by every checkout on a machine (/tmp/torchinductor_$USER),
# and its key does not cover a custom op's fake kernel: a graph compiled in another checkout, whose
# fake kernels give other shapes, would be replayed here. Each checkout gets its own cache.
os.environ.setdefault(
    "TORCHINDUCTOR_CACHE_DIR", os.path.join(os.path.dirname(os.path.dirname(__file__)), "build", "inductor-cache")
)

# Under pytest-xdist (pyproject.toml runs one worker per core, at most 4) the workers share the
# cores: each gets its share of torch's threads, so that they do not oversubscribe them. Tests
# that need several threads set them themselves (test_threads.py, assert_deterministic).
if os.environ.get("PYTEST_XDIST_WORKER_COUNT"):
    torch.set_num_threads(max(1, torch.get_num_threads() // int(os.environ["PYTEST_XDIST_WORKER_COUNT"])))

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
