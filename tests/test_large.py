"""Large inputs: one dimension above 65,536, and (slow) a batch whose table exceeds 2^31 elements.

All index arithmetic in the kernels must be 64-bit. The cheap tests use 1 x 100,000 and
100,000 x 1 images (one dimension above 2^16, so 32-bit ``i * W + j`` products of a square image
of that width would overflow, and SIMD tails, cache blocking and thread splits all get exercised
on a long axis). The slow test (``-m slow``; CI runs ``-m "not slow"``) builds a float32 table
of 2.16e9 > 2^31 elements (8.7 GB) from a stride-0 expanded input and checks its last planes,
then samples boxes from it with ``box_sample``.

:func:`address_space_limit` is also used by ``test_errors.py``: it caps the process's address
space for the duration of a test, so that an operator that tries to materialise a huge tensor
gets a clean allocation error instead of pushing the (shared) machine into the OOM killer.
"""

from __future__ import annotations

import pytest
import torch
from _util import GiB, address_space_limit
from reference import BORDERS, box_filter_ref, box_sample_ref, sat_ref

import torchsat


def _mem_available() -> int:
    with open("/proc/meminfo") as f:
        for line in f:
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    return 0


LONG = 100_000
# Table entries along the long axis reach ~LONG/2 (values in [0, 1)); a box mean is a difference
# of entries, so its float64 error is a few ulps of LONG: 16 * 2^-53 * 1e5 ~ 1.8e-10.
ATOL_LONG = 16 * 2.0**-53 * LONG


@pytest.mark.parametrize("shape", [(1, LONG), (LONG, 1), (2, 1, LONG), (3, LONG, 1)])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.uint8])
@pytest.mark.parametrize("algorithm", ["auto", "doubling"])
def test_sat_long_axis(shape: tuple[int, ...], dtype: torch.dtype, algorithm: str, gen: torch.Generator) -> None:
    if dtype.is_floating_point:
        # Small integers: float32 prefix sums stay exact up to 2^24, so the comparison is exact
        # for float64 and tight for float32 (sum < 4e5 here).
        x = torch.randint(0, 4, shape, generator=gen).to(dtype)
    else:
        x = torch.randint(0, 256, shape, generator=gen, dtype=dtype)
    out = torchsat.sat(x, algorithm=algorithm)
    ref = sat_ref(x)
    assert out.shape == ref.shape
    assert torch.equal(out.to(ref.dtype), ref)


@pytest.mark.parametrize("shape", [(1, 1, 1, LONG), (1, 1, LONG, 1)])
@pytest.mark.parametrize("border", BORDERS)
def test_box_filter_long_axis(shape: tuple[int, ...], border: str, gen: torch.Generator) -> None:
    x = torch.rand(shape, generator=gen, dtype=torch.float64)
    radius = 2.5  # 5-pixel boxes: cells c-2 .. c+2
    out = torchsat.box_filter(x, radius, border=border)
    assert out.shape == x.shape and out.dtype == x.dtype
    axis = x.dim() - 1 if shape[-1] == LONG else x.dim() - 2
    # The reference is a Python loop over pixels, so compare 16-pixel stretches at both ends and
    # in the middle. Each stretch is cut out with a margin of 3 pixels (more than the box reaches)
    # filled the way the border rule fills it: the neighbouring pixels inside the image, and at
    # the ends of the axis the border's own continuation (none for zero/normalize/replicate,
    # where the cut-out's end is the image's end and the reference applies the same rule).
    pad = 3
    if border == "circular":
        ext = torch.cat([x.narrow(axis, LONG - pad, pad), x, x.narrow(axis, 0, pad)], axis)
    elif border == "symmetric":  # half-sample symmetric: x[-1] = x[0], x[N] = x[N-1]
        head, tail = x.narrow(axis, 0, pad).flip(axis), x.narrow(axis, LONG - pad, pad).flip(axis)
        ext = torch.cat([head, x, tail], axis)
    elif border == "reflect":  # whole-sample symmetric: x[-1] = x[1], x[N] = x[N-2]
        head, tail = x.narrow(axis, 1, pad).flip(axis), x.narrow(axis, LONG - pad - 1, pad).flip(axis)
        ext = torch.cat([head, x, tail], axis)
    else:
        ext = None
    for start in (0, LONG // 2 - 8, LONG - 16):
        if ext is not None:
            window, inner = ext.narrow(axis, start, 16 + 2 * pad), pad
        else:
            lo, hi = max(start - pad, 0), min(start + 16 + pad, LONG)
            window, inner = x.narrow(axis, lo, hi - lo), start - lo
        ref = box_filter_ref(window, radius, radius, border).narrow(axis, inner, 16)
        torch.testing.assert_close(out.narrow(axis, start, 16), ref, rtol=1e-12, atol=ATOL_LONG)


def test_box_sample_long_axis(gen: torch.Generator) -> None:
    x = torch.rand(1, 2, 1, LONG, generator=gen, dtype=torch.float64)
    table = torchsat.sat(x)
    # Box centres at both ends and in the middle of the long axis, 3-pixel-wide boxes.
    cols = torch.tensor([0.5, 1.7, LONG / 2 + 0.25, LONG - 2.2, LONG - 0.5], dtype=torch.float64)
    gx = cols * 2 / LONG - 1
    grid = torch.stack([gx, torch.zeros_like(gx)], -1).reshape(1, 1, -1, 2)
    half = torch.tensor([1.5 * 2 / LONG, 1.0], dtype=torch.float64)
    out = torchsat.box_sample(table, grid, half, border="zero")
    # Reference on a window around each centre (the box never leaves it).
    for k, c in enumerate(cols.tolist()):
        lo = max(int(c) - 8, 0)
        hi = min(int(c) + 8, LONG)
        win = x[..., lo:hi]
        w = hi - lo
        g = torch.tensor([[[[(c - lo) * 2 / w - 1, 0.0]]]], dtype=torch.float64)
        h = torch.tensor([1.5 * 2 / w, 1.0], dtype=torch.float64)
        ref = box_sample_ref(win, g, h, "zero")
        torch.testing.assert_close(out[..., k : k + 1], ref, rtol=1e-12, atol=ATOL_LONG)


@pytest.mark.slow
def test_table_above_2_31_elements() -> None:
    """A float32 table of 32,769 x 257 x 257 = 2.16e9 > 2^31 elements (8.7 GB)."""
    n, h, w = 32_769, 256, 256
    elements = n * (h + 1) * (w + 1)
    assert elements > 2**31
    need = elements * 4
    free = _mem_available()
    if free < need + 3 * GiB:
        pytest.skip(f"needs about {(need + 3 * GiB) / GiB:.1f} GiB free, {free / GiB:.1f} GiB available")
    g = torch.Generator().manual_seed(2005)
    # Small integers: every plane's float32 sums are exact (< 2^24), so planes compare exactly.
    plane = torch.randint(0, 8, (1, 1, h, w), generator=g).float()
    x = plane.expand(n, 1, h, w)  # stride 0 along the batch: no input memory
    with address_space_limit(need + 2 * GiB):
        table = torchsat.sat(x)
    assert table.shape == (n, 1, h + 1, w + 1) and table.dtype == torch.float32
    expected = sat_ref(plane).float()
    # Every plane equals the single-plane table; planes past element 2^31 included.
    first_past = 2**31 // ((h + 1) * (w + 1))
    for b in (0, first_past - 1, first_past, first_past + 1, n - 1):
        assert torch.equal(table[b : b + 1], expected), f"plane {b}"
    assert torch.equal(table, expected.expand_as(table))
    # box_sample reads the 8.7 GB table: the same box in every batch entry gives the same value.
    grid = torch.tensor([0.3, -0.6]).reshape(1, 1, 1, 2).expand(n, 1, 1, 2)
    half = torch.tensor([0.1, 0.05])
    out = torchsat.box_sample(table, grid, half)
    ref = box_sample_ref(plane, grid[:1].double(), half.double(), "zero")
    torch.testing.assert_close(out[-1:].double(), ref, rtol=1e-5, atol=1e-5)
    assert torch.equal(out, out[:1].expand_as(out))
