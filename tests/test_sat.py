"""Tests for ``torchsat.sat`` / ``torch.ops.torchsat.sat`` against the float64/int64 reference."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch
from reference import sat_backward_ref, sat_ref
from torch.autograd import gradcheck, gradgradcheck

import torchsat

ALGORITHMS = ("auto", "doubling")
FLOAT_DTYPES = (torch.float32, torch.float64, torch.float16, torch.bfloat16)
INT_DTYPES = (torch.uint8, torch.int8, torch.int16, torch.int32, torch.int64, torch.bool)
ALL_DTYPES = FLOAT_DTYPES + INT_DTYPES
SHAPES = [(1, 1), (1, 17), (17, 1), (7, 13), (31, 37), (48, 80), (3, 129), (65, 2)]
ERRORS = (RuntimeError, ValueError, TypeError)


def expected_dtype(dtype: torch.dtype) -> torch.dtype:
    if dtype in (torch.float32, torch.float64):
        return dtype
    if dtype in (torch.float16, torch.bfloat16):
        return torch.float32
    return torch.int64


def rand(shape: tuple[int, ...], dtype: torch.dtype, gen: torch.Generator) -> torch.Tensor:
    """Random values filling most of each integer type's range, or [-1, 1) for floats."""
    if dtype.is_floating_point:
        return (torch.rand(shape, generator=gen, dtype=torch.float64) * 2 - 1).to(dtype)
    if dtype == torch.bool:
        return torch.randint(0, 2, shape, generator=gen).bool()
    info = torch.iinfo(dtype)
    lo, hi = max(info.min, -(2**40)), min(info.max, 2**40)
    return torch.randint(lo, hi, shape, generator=gen, dtype=torch.int64).to(dtype)


def assert_sat_matches(out: torch.Tensor, x: torch.Tensor) -> None:
    """Exact for integer input; float error within a summation-order-independent bound."""
    assert out.shape == (*x.shape[:-2], x.shape[-2] + 1, x.shape[-1] + 1)
    ref = sat_ref(x)
    if not out.dtype.is_floating_point:
        assert out.dtype == torch.int64
        assert torch.equal(out, ref)
        return
    h, w = x.shape[-2:]
    eps = torch.finfo(out.dtype).eps
    bound = sat_ref(x.double().abs()) * (h + w + 4) * eps + torch.finfo(out.dtype).tiny
    err = (out.double() - ref).abs()
    worst = err.argmax() if err.numel() else 0
    assert (err <= bound).all(), f"max err {err.max():.3g}, bound there {bound.flatten()[worst]:.3g}"


@pytest.mark.parametrize("shape", SHAPES, ids=str)
@pytest.mark.parametrize("algorithm", ALGORITHMS)
@pytest.mark.parametrize("dtype", ALL_DTYPES, ids=str)
def test_values(dtype: torch.dtype, algorithm: str, shape: tuple[int, int], gen: torch.Generator) -> None:
    x = rand((2, *shape), dtype, gen)
    out = torchsat.sat(x, algorithm=algorithm)
    assert out.dtype == expected_dtype(dtype)
    assert_sat_matches(out, x)


@pytest.mark.parametrize("lead", [(), (1,), (2, 3), (2, 1, 3)], ids=str)
@pytest.mark.parametrize("algorithm", ALGORITHMS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.int32], ids=str)
def test_leading_dims(lead: tuple[int, ...], algorithm: str, dtype: torch.dtype, gen: torch.Generator) -> None:
    x = rand((*lead, 11, 23), dtype, gen)
    out = torchsat.sat(x, algorithm=algorithm)
    assert_sat_matches(out, x)
    # Each plane is independent of the others.
    planes = x.reshape(-1, 11, 23)
    flat = out.reshape(-1, 12, 24)
    for p in range(planes.shape[0]):
        torch.testing.assert_close(flat[p], torchsat.sat(planes[p], algorithm=algorithm), rtol=0, atol=0)


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_large(algorithm: str, gen: torch.Generator) -> None:
    x = torch.rand(1009, 1031, generator=gen)
    out = torchsat.sat(x, algorithm=algorithm)
    assert out.dtype == torch.float32
    assert_sat_matches(out, x)


def test_import_without_importing_torch_first(tmp_path: Path) -> None:
    # `python -c "import torchsat"` and `python -m torchsat` import the package before torch.
    code = "import torchsat; print(int(torchsat.sat(__import__('torch').ones(2, 2))[-1, -1]))"
    res = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0 and res.stdout.strip() == "4", res.stderr[-2000:]


def test_the_op_is_registered(gen: torch.Generator) -> None:
    x = torch.rand(5, 6, generator=gen)
    torch.testing.assert_close(torch.ops.torchsat.sat(x), torchsat.sat(x), rtol=0, atol=0)
    torch.testing.assert_close(
        torch.ops.torchsat.sat(x, dtype=torch.float64, algorithm="doubling"),
        torchsat.sat(x, dtype=torch.float64, algorithm="doubling"),
        rtol=0,
        atol=0,
    )


@pytest.mark.parametrize("shape", [(0, 5), (5, 0), (0, 0), (0, 3, 4), (2, 0, 4), (3, 4, 0)], ids=str)
@pytest.mark.parametrize("algorithm", ALGORITHMS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float16, torch.uint8], ids=str)
def test_empty(shape: tuple[int, ...], algorithm: str, dtype: torch.dtype) -> None:
    x = torch.zeros(shape, dtype=dtype)
    out = torchsat.sat(x, algorithm=algorithm)
    assert out.shape == (*shape[:-2], shape[-2] + 1, shape[-1] + 1)
    assert out.dtype == expected_dtype(dtype)
    assert torch.count_nonzero(out) == 0


def test_empty_backward() -> None:
    x = torch.zeros(0, 4, dtype=torch.float64, requires_grad=True)
    torchsat.sat(x).sum().backward()
    assert x.grad is not None and x.grad.shape == (0, 4)


def _layouts(gen: torch.Generator, dtype: torch.dtype) -> Iterator[tuple[str, torch.Tensor]]:
    base = rand((2, 3, 20, 34), dtype, gen)
    yield "slice", base[:, 1:, 2:17:2, 1::3]
    yield "transposed", base.transpose(-1, -2)
    yield "permuted", base.permute(3, 1, 2, 0)
    yield "channels_last", base.contiguous(memory_format=torch.channels_last)
    yield "expanded_batch", base[:1, :1].expand(4, 3, 20, 34)
    yield "broadcast_columns", rand((9, 1), dtype, gen).expand(9, 13)
    yield "broadcast_rows", rand((1, 13), dtype, gen).expand(9, 13)
    yield "offset", base[1, 2, 3:, 5:]


@pytest.mark.parametrize("algorithm", ALGORITHMS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.bfloat16, torch.int16], ids=str)
def test_strides(algorithm: str, dtype: torch.dtype, gen: torch.Generator) -> None:
    for name, x in _layouts(gen, dtype):
        out = torchsat.sat(x, algorithm=algorithm)
        try:
            assert_sat_matches(out, x)
        except AssertionError as e:
            raise AssertionError(f"layout {name}: {e}") from e
        ref = torchsat.sat(x.contiguous(), algorithm=algorithm)
        if name == "channels_last" and algorithm == "auto" and x.dtype.is_floating_point:
            # a channels-last table scans each row lane by lane: float64 rounding apart, and its layout kept
            assert out.is_contiguous(memory_format=torch.channels_last)
            torch.testing.assert_close(out, ref, rtol=1e-12, atol=1e-12 * float(ref.abs().amax()), msg=name)
        else:
            # Same as the contiguous copy, bit for bit.
            assert torch.equal(out, ref), name


@pytest.mark.parametrize("algorithm", ALGORITHMS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float16, torch.bfloat16], ids=str)
def test_dtype_widening(algorithm: str, dtype: torch.dtype, gen: torch.Generator) -> None:
    x = torch.rand(37, 53, generator=gen).to(dtype)
    out = torchsat.sat(x, dtype=torch.float64, algorithm=algorithm)
    assert out.dtype == torch.float64
    torch.testing.assert_close(out, sat_ref(x), rtol=1e-13, atol=1e-12)


def test_dtype_same_as_default(gen: torch.Generator) -> None:
    x = torch.rand(6, 7, generator=gen)
    assert torch.equal(torchsat.sat(x, dtype=torch.float32), torchsat.sat(x))
    xi = torch.randint(0, 255, (6, 7), generator=gen, dtype=torch.uint8)
    assert torch.equal(torchsat.sat(xi, dtype=torch.int64), sat_ref(xi))
    out = torchsat.sat(xi, dtype=torch.float64)
    assert out.dtype == torch.float64 and torch.equal(out, sat_ref(xi).double())


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_int32_overflow_boundary(algorithm: str, gen: torch.Generator) -> None:
    # Values near 2**31 / (H * W) * 64: the table passes 2**31 within the first rows.
    h, w = 40, 50
    x = torch.randint(2**31 // (h * w) * 60, 2**31 // (h * w) * 64, (h, w), generator=gen, dtype=torch.int32)
    out = torchsat.sat(x, algorithm=algorithm)
    ref = sat_ref(x)
    assert ref.max() > 2**31 * 50
    assert out.dtype == torch.int64 and torch.equal(out, ref)
    # Just past the boundary: only the last table entries exceed 2**31 - 1.
    base = 2**31 // (h * w)
    x = torch.randint(base, base + 3, (h, w), generator=gen, dtype=torch.int32)
    ref = sat_ref(x)
    assert ref[-1, -1] > 2**31 - 1 and ref[-2, -2] < 2**31
    assert torch.equal(torchsat.sat(x, algorithm=algorithm), ref)
    # Extremes of int32, both signs.
    e = torch.tensor([[2**31 - 1, -(2**31)], [2**31 - 1, 2**31 - 1]], dtype=torch.int32).repeat(8, 8)
    assert torch.equal(torchsat.sat(e, algorithm=algorithm), sat_ref(e))


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_int64_exact_beyond_float64(algorithm: str, gen: torch.Generator) -> None:
    # Sums past 2**53 where float64 accumulation would round.
    x = torch.randint(2**46, 2**47, (30, 40), generator=gen, dtype=torch.int64)
    x[0, 0] = 1
    out = torchsat.sat(x, algorithm=algorithm)
    ref = sat_ref(x)
    assert ref.max() > 2**53
    assert torch.equal(out, ref)


def test_uint8_saturating_values() -> None:
    x = torch.full((300, 301), 255, dtype=torch.uint8)
    for algorithm in ALGORITHMS:
        assert torch.equal(torchsat.sat(x, algorithm=algorithm), sat_ref(x))


# ----------------------------------------------------------------------------- generic ATen path


@pytest.mark.parametrize("algorithm", ALGORITHMS)
@pytest.mark.parametrize(
    "dtype", [torch.float32, torch.float64, torch.float16, torch.bfloat16, torch.uint8, torch.int32], ids=str
)
def test_generic_path(algorithm: str, dtype: torch.dtype, gen: torch.Generator) -> None:
    for shape in [(1, 1), (7, 13), (2, 3, 33, 17), (0, 4)]:
        x = rand(shape, dtype, gen)
        out = torch.ops.torchsat._sat_generic(x, None, algorithm)
        assert out.dtype == expected_dtype(dtype)
        assert_sat_matches(out, x)
    x = rand((3, 20, 30), dtype, gen).transpose(-1, -2)[:, ::2]
    assert_sat_matches(torch.ops.torchsat._sat_generic(x, None, algorithm), x)
    if dtype.is_floating_point:
        x = rand((9, 10), dtype, gen)
        out = torch.ops.torchsat._sat_generic(x, torch.float64, algorithm)
        assert out.dtype == torch.float64
        torch.testing.assert_close(out, sat_ref(x), rtol=1e-13, atol=1e-12)


# ----------------------------------------------------------------------------- autograd


@pytest.mark.parametrize("algorithm", ALGORITHMS)
@pytest.mark.parametrize("shape", [(1, 1), (3, 4), (2, 5, 3), (2, 1, 4, 2)], ids=str)
def test_gradcheck(algorithm: str, shape: tuple[int, ...], gen: torch.Generator) -> None:
    x = torch.rand(shape, generator=gen, dtype=torch.float64, requires_grad=True)
    assert gradcheck(lambda t: torchsat.sat(t, algorithm=algorithm), (x,))
    assert gradgradcheck(lambda t: torchsat.sat(t, algorithm=algorithm), (x,))


def test_gradcheck_noncontiguous(gen: torch.Generator) -> None:
    base = torch.rand(6, 5, generator=gen, dtype=torch.float64)
    x = base.t().detach().requires_grad_()
    assert gradcheck(torchsat.sat, (x,))
    assert gradgradcheck(torchsat.sat, (x,))


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_backward_matches_reference(algorithm: str, gen: torch.Generator) -> None:
    x = torch.rand(2, 19, 27, generator=gen, requires_grad=True)
    g = torch.rand(2, 20, 28, generator=gen)
    (torchsat.sat(x, algorithm=algorithm) * g).sum().backward()
    assert x.grad.dtype == torch.float32
    torch.testing.assert_close(x.grad.double(), sat_backward_ref(g), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16], ids=str)
def test_backward_half_input(dtype: torch.dtype, gen: torch.Generator) -> None:
    x = torch.rand(5, 7, generator=gen).to(dtype).requires_grad_()
    g = torch.rand(6, 8, generator=gen)
    (torchsat.sat(x) * g).sum().backward()
    assert x.grad.dtype == dtype
    torch.testing.assert_close(x.grad, sat_backward_ref(g).to(dtype))


def test_backward_widened_dtype(gen: torch.Generator) -> None:
    x = torch.rand(5, 7, generator=gen, requires_grad=True)
    g = torch.rand(6, 8, generator=gen, dtype=torch.float64)
    (torchsat.sat(x, dtype=torch.float64) * g).sum().backward()
    assert x.grad.dtype == torch.float32
    torch.testing.assert_close(x.grad, sat_backward_ref(g).float())


def test_integer_input_has_no_grad(gen: torch.Generator) -> None:
    out = torchsat.sat(torch.randint(0, 9, (4, 4), generator=gen, dtype=torch.int32))
    assert not out.requires_grad


def test_opcheck_sat(gen: torch.Generator) -> None:
    op = torch.ops.torchsat.sat.default
    samples = [
        ((torch.rand(4, 5, generator=gen, requires_grad=True),), {}),
        ((torch.rand(2, 3, 7, generator=gen, dtype=torch.float64),), {"algorithm": "doubling"}),
        ((torch.rand(3, 6, generator=gen, requires_grad=True),), {"dtype": torch.float64}),
        ((torch.rand(2, 3, 5, 4, generator=gen).to(memory_format=torch.channels_last),), {}),
        ((torch.rand(6, 4, generator=gen, dtype=torch.float64, requires_grad=True).t(),), {}),
        ((torch.rand(3, 5, generator=gen).half(),), {}),
        ((torch.randint(0, 100, (3, 5), generator=gen, dtype=torch.int32),), {}),
        ((torch.randint(0, 2, (4, 3), generator=gen).bool(),), {"algorithm": "doubling"}),
        ((torch.zeros(0, 3),), {}),
    ]
    for args, kwargs in samples:
        torch.library.opcheck(op, args, kwargs)


@pytest.mark.parametrize("name", ["_sat_backward", "_sat_backward_generic"])
def test_sat_backward_op(name: str, gen: torch.Generator) -> None:
    op = getattr(torch.ops.torchsat, name).default
    samples = [
        torch.rand(2, 5, 6, generator=gen, dtype=torch.float64, requires_grad=True),
        torch.rand(5, 6, generator=gen),
        torch.rand(1, 1, generator=gen, requires_grad=True),
        torch.rand(3, 8, 4, generator=gen, dtype=torch.float64).transpose(-1, -2),
        torch.rand(2, 3, 4, 5, generator=gen).to(memory_format=torch.channels_last),
    ]
    for g in samples:
        out = op(g)
        assert out.shape == (*g.shape[:-2], g.shape[-2] - 1, g.shape[-1] - 1)
        assert out.dtype == g.dtype
        torch.testing.assert_close(out.double(), sat_backward_ref(g), rtol=1e-6, atol=1e-5)
        torch.library.opcheck(op, (g,))


def test_sat_backward_gradcheck(gen: torch.Generator) -> None:
    g = torch.rand(2, 3, 4, generator=gen, dtype=torch.float64, requires_grad=True)
    assert gradcheck(torch.ops.torchsat._sat_backward, (g,))
    assert gradgradcheck(torch.ops.torchsat._sat_backward, (g,))


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_compile_dynamic(algorithm: str, gen: torch.Generator) -> None:
    torch._dynamo.reset()

    def f(x: torch.Tensor) -> torch.Tensor:
        return torchsat.sat(x * 2.0, algorithm=algorithm)[..., 1:, 1:] - 1.0

    # aot_eager: capture, fake kernels and AOT autograd; Inductor runs every op in test_nn/test_func
    cf = torch.compile(f, fullgraph=True, dynamic=True, backend="aot_eager")
    for shape in [(5, 7), (3, 9, 4), (12, 31)]:
        x = torch.rand(shape, generator=gen, requires_grad=True)
        out = cf(x)
        torch.testing.assert_close(out, f(x))
        (gc,) = torch.autograd.grad(out.sum(), x)
        (ge,) = torch.autograd.grad(f(x).sum(), x)
        torch.testing.assert_close(gc, ge)


# ----------------------------------------------------------------------------- errors


@pytest.mark.parametrize("shape", [(), (5,)], ids=str)
def test_error_too_few_dims(shape: tuple[int, ...]) -> None:
    with pytest.raises(ERRORS, match=r"(?i)input") as info:
        torchsat.sat(torch.zeros(shape))
    assert "2" in str(info.value)


@pytest.mark.parametrize("dtype", [torch.complex64, torch.complex128], ids=str)
def test_error_complex(dtype: torch.dtype) -> None:
    with pytest.raises(ERRORS, match=r"(?i)input") as info:
        torchsat.sat(torch.zeros(3, 3, dtype=dtype))
    assert "complex" in str(info.value).lower()


def test_error_unknown_algorithm() -> None:
    with pytest.raises(ERRORS, match=r"(?i)algorithm.*bogus|bogus.*algorithm"):
        torchsat.sat(torch.zeros(3, 3), algorithm="bogus")
    with pytest.raises(ERRORS, match=r"(?i)algorithm"):
        torch.ops.torchsat.sat(torch.zeros(3, 3), algorithm="bogus")


@pytest.mark.parametrize(
    "in_dtype, out_dtype",
    [
        (torch.float32, torch.float16),
        (torch.float32, torch.int32),
        (torch.float32, torch.complex64),
        (torch.float64, torch.bfloat16),
        (torch.uint8, torch.int16),
    ],
    ids=str,
)
def test_error_bad_dtype(in_dtype: torch.dtype, out_dtype: torch.dtype) -> None:
    with pytest.raises(ERRORS, match=r"(?i)dtype"):
        torchsat.sat(torch.ones(3, 3, dtype=in_dtype), dtype=out_dtype)


# ----------------------------------------------------------------------------- threads and SIMD


@pytest.mark.usefixtures("restore_threads")
@pytest.mark.parametrize("algorithm", ALGORITHMS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.int32], ids=str)
def test_threads_bitwise(algorithm: str, dtype: torch.dtype, gen: torch.Generator) -> None:
    x = rand((3, 2, 257, 190), dtype, gen)
    xb = torch.rand(1, 700, 650, generator=gen).to(dtype)  # one big plane: parallel over row blocks
    results = []
    for n in (1, 2):
        torch.set_num_threads(n)
        res = [torchsat.sat(x, algorithm=algorithm), torchsat.sat(xb, algorithm=algorithm)]
        if dtype.is_floating_point:
            xg = x.clone().requires_grad_()
            torchsat.sat(xg, algorithm=algorithm).sum().backward()
            res.append(xg.grad)
        results.append(res)
    for a, b in zip(*results):
        assert torch.equal(a, b)


def test_simd_paths(simd_level: str, gen: torch.Generator) -> None:
    assert torchsat._C.build_config()["simd"] == simd_level
    for dtype in (torch.float32, torch.float64, torch.bfloat16, torch.uint8, torch.int32, torch.int64):
        for shape in [(1, 1), (3, 1), (5, 7), (2, 9, 31), (33, 65), (130, 257)]:
            for algorithm in ALGORITHMS:
                x = rand(shape, dtype, gen)
                assert_sat_matches(torchsat.sat(x, algorithm=algorithm), x)
    x = torch.rand(3, 45, 77, generator=gen, requires_grad=True)
    g = torch.rand(3, 46, 78, generator=gen)
    (torchsat.sat(x) * g).sum().backward()
    torch.testing.assert_close(x.grad.double(), sat_backward_ref(g), rtol=1e-5, atol=1e-5)


# ------------------------------------------------------------------------------------ out=
@pytest.mark.parametrize("dtype", (torch.float32, torch.float64, torch.uint8, torch.int32, torch.bfloat16))
@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_out_matches_new_table(dtype: torch.dtype, algorithm: str, gen: torch.Generator) -> None:
    x = rand((2, 37, 53), dtype, gen)
    out = torch.full((2, 38, 54), 7, dtype=expected_dtype(dtype))  # stale values are overwritten
    res = torchsat.sat(x, algorithm=algorithm, out=out)
    assert res is out
    assert torch.equal(out, torchsat.sat(x, algorithm=algorithm))


def test_out_reused_and_resized(gen: torch.Generator) -> None:
    out = torch.empty(0)
    for shape in [(5, 7), (3, 9, 4), (5, 7)]:
        x = rand(shape, torch.float32, gen)
        assert torchsat.sat(x, out=out) is out
        assert out.shape == (*shape[:-2], shape[-2] + 1, shape[-1] + 1)
        assert torch.equal(out, torchsat.sat(x))


def test_out_widened_dtype_and_empty(gen: torch.Generator) -> None:
    x = rand((6, 5), torch.float32, gen)
    out = torch.empty(7, 6, dtype=torch.float64)
    torchsat.sat(x, dtype=torch.float64, out=out)
    assert torch.equal(out, torchsat.sat(x, dtype=torch.float64))
    e = torch.empty(2, 0, 4)
    assert torch.equal(torchsat.sat(e, out=torch.empty(2, 1, 5)), torch.zeros(2, 1, 5))


def test_out_noncontiguous_and_aliasing(gen: torch.Generator) -> None:
    x = rand((9, 11), torch.float64, gen)
    ref = torchsat.sat(x)
    base = torch.zeros(12, 10, dtype=torch.float64)
    view = base.t()  # (10, 12), not contiguous
    torchsat.sat(x, out=view)
    assert torch.equal(view, ref)
    buf = torch.zeros(10, 12, dtype=torch.float64)
    inp = buf[:9, :11]  # out overlaps its own input
    inp.copy_(x)
    torchsat.sat(inp, out=buf)
    assert torch.equal(buf, ref)


def test_out_errors(gen: torch.Generator) -> None:
    x = rand((4, 5), torch.float32, gen)
    with pytest.raises(RuntimeError, match=r"sat\(\): expected out of dtype torch.float32"):
        torchsat.sat(x, out=torch.empty(5, 6, dtype=torch.float64))
    with pytest.raises(RuntimeError, match=r"sat\(\): out= does not support automatic differentiation"):
        torchsat.sat(x.requires_grad_(), out=torch.empty(5, 6))
    with torch.no_grad():
        torchsat.sat(x, out=torch.empty(5, 6))


def test_out_op_overload(gen: torch.Generator) -> None:
    x = rand((3, 8, 6), torch.float64, gen)
    out = torch.empty(3, 9, 7, dtype=torch.float64)
    torch.ops.torchsat.sat.out(x, None, "doubling", out=out)
    assert torch.equal(out, torchsat.sat(x, algorithm="doubling"))


def test_opcheck_sat_out(gen: torch.Generator) -> None:
    x = rand((2, 6, 7), torch.float32, gen)
    torch.library.opcheck(torch.ops.torchsat.sat.out, (x, None, "auto"), {"out": torch.empty(2, 7, 8)})
