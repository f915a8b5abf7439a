"""Threads and determinism: concurrent calls, thread counts, repeated runs, deterministic mode.

- Calls from several Python threads at once (the GIL is released inside the kernels, and each
  call itself runs ``at::parallel_for``) give the same bits as the same calls made one by one.
- Forward results are bitwise identical for ``torch.set_num_threads(1)`` and ``(2)`` and from run
  to run; gradients are bitwise identical from run to run for a given thread count.
- ``torch.use_deterministic_algorithms(True)`` is honoured: the operators run (no "does not have
  a deterministic implementation" error) and give the same bits. Deterministic mode also fills
  uninitialised memory with NaN, so a kernel that reads an output it never wrote shows up here.

The inputs are big enough for ``at::parallel_for`` to split the work over both threads.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor

import pytest
import torch

import torchsat

Case = Callable[[], tuple[torch.Tensor, ...]]


def _cases(seed: int) -> dict[str, Case]:
    """Named calls (forward, or forward + backward) on fresh inputs drawn from ``seed``."""
    g = torch.Generator().manual_seed(seed)
    img32 = torch.rand(3, 2, 101, 257, generator=g) * 2 - 1
    img64 = torch.rand(1, 1, 320, 240, generator=g, dtype=torch.float64)
    img_tall = torch.rand(1, 3, 1100, 40, generator=g, dtype=torch.float64)
    img_u8 = torch.randint(0, 256, (4, 257, 263), generator=g, dtype=torch.uint8)
    radius = torch.rand(1, 1, 101, 257, generator=g) * 6
    n, ho, wo = 3, 64, 96
    grid = torch.rand(n, ho, wo, 2, generator=g) * 2.2 - 1.1
    half = torch.rand(n, ho, wo, 2, generator=g) * 0.2
    table = torchsat.sat(img32)

    def grads(out: torch.Tensor, *inputs: torch.Tensor) -> tuple[torch.Tensor, ...]:
        w = torch.linspace(-1, 1, out.numel(), dtype=out.dtype).reshape(out.shape)
        return (out, *torch.autograd.grad(out, inputs, w))

    def sat_grad() -> tuple[torch.Tensor, ...]:
        x = img32.clone().requires_grad_()
        return grads(torchsat.sat(x), x)

    def box_filter_grad() -> tuple[torch.Tensor, ...]:
        x = img32.clone().requires_grad_()
        r = radius.clone().requires_grad_()
        return grads(torchsat.box_filter(x, r, border="reflect"), x, r)

    def box_sample_grad() -> tuple[torch.Tensor, ...]:
        t = table.clone().requires_grad_()
        gr = grid.clone().requires_grad_()
        h = half.clone().requires_grad_()
        return grads(torchsat.box_sample(t, gr, h, border="normalize"), t, gr, h)

    return {
        "sat_f32": lambda: (torchsat.sat(img32),),
        "sat_f64_doubling": lambda: (torchsat.sat(img64, algorithm="doubling"),),
        "sat_u8": lambda: (torchsat.sat(img_u8),),
        "sat_f32_to_f64": lambda: (torchsat.sat(img32, dtype=torch.float64),),
        "box_filter": lambda: (torchsat.box_filter(img32, radius, border="zero"),),
        "box_filter_pair_f32_table": lambda: (
            torchsat.box_filter(img64, (2.5, 7.25), border="wrap", table_dtype=torch.float32),
        ),
        "box_filter_offset_mean": lambda: (torchsat.box_filter(img32, 3.0, value_offset="mean"),),
        # bands of rows whose count balances three planes over the threads
        "box_filter_tall_box": lambda: (torchsat.box_filter(img_tall, (300.5, 5.5), border="reflect"),),
        "box_sample": lambda: (torchsat.box_sample(table, grid, half, border="replicate"),),
        "sat_grad": sat_grad,
        "box_filter_grad": box_filter_grad,
        "box_sample_grad": box_sample_grad,
    }


NAMES = list(_cases(0))


def _assert_bitwise(a: tuple[torch.Tensor, ...], b: tuple[torch.Tensor, ...], what: str) -> None:
    assert len(a) == len(b)
    for k, (x, y) in enumerate(zip(a, b)):
        assert x.dtype == y.dtype and x.shape == y.shape, f"{what}: output {k}"
        # Bitwise, NaN included: compare the raw bytes.
        assert torch.equal(x.contiguous().view(torch.uint8), y.contiguous().view(torch.uint8)), (
            f"{what}: output {k} differs in {int((x != y).sum())} elements"
        )


@pytest.fixture
def threads(restore_threads: None) -> Iterator[Callable[[int], None]]:  # noqa: ARG001
    yield torch.set_num_threads


@pytest.fixture
def deterministic() -> Iterator[None]:
    was = torch.are_deterministic_algorithms_enabled()
    warn_only = torch.is_deterministic_algorithms_warn_only_enabled()
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(was, warn_only=warn_only)


@pytest.mark.parametrize("name", NAMES)
def test_thread_counts_and_runs_give_identical_bits(name: str, threads: Callable[[int], None]) -> None:
    call = _cases(1)[name]
    threads(1)
    one = call()
    _assert_bitwise(one, call(), f"{name}: two runs with 1 thread")
    threads(2)
    two = call()
    _assert_bitwise(two, call(), f"{name}: two runs with 2 threads")
    # Forward values agree across thread counts (gradients only run to run, see the docstring).
    _assert_bitwise(one[:1], two[:1], f"{name}: forward, 1 vs 2 threads")


def test_concurrent_python_threads_equal_serial(threads: Callable[[int], None]) -> None:
    threads(2)
    inputs = [_cases(seed) for seed in (11, 12)]
    jobs = [(k, name) for k in range(len(inputs)) for name in NAMES]
    serial = {job: inputs[job[0]][job[1]]() for job in jobs}
    barrier = threading.Barrier(4)

    def worker(offset: int) -> list[tuple[tuple[int, str], tuple[torch.Tensor, ...]]]:
        barrier.wait()  # start together, so the calls overlap
        order = jobs[offset:] + jobs[:offset]
        return [(job, inputs[job[0]][job[1]]()) for job in order]

    with ThreadPoolExecutor(max_workers=4) as pool:
        results = list(pool.map(worker, [0, 5, 11, 16]))
    for per_thread in results:
        for job, got in per_thread:
            _assert_bitwise(got, serial[job], f"{job[1]} (input {job[0]}) from a concurrent thread")


@pytest.mark.parametrize("name", NAMES)
def test_use_deterministic_algorithms_is_honoured(name: str, deterministic: None) -> None:  # noqa: ARG001
    call = _cases(2)[name]
    torch.use_deterministic_algorithms(False)
    expected = call()
    torch.use_deterministic_algorithms(True)
    assert torch.utils.deterministic.fill_uninitialized_memory
    got = call()
    _assert_bitwise(got, expected, f"{name} under torch.use_deterministic_algorithms(True)")
    _assert_bitwise(call(), expected, f"{name}: second run in deterministic mode")
