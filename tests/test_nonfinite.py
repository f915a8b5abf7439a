"""Non-finite values stay local: box_filter returns, per box, what direct summation would.

A summed-area table turns one NaN or Inf pixel into a non-finite quadrant (everything below and
to the right of it), and ``Inf - Inf`` then makes boxes that never touch the bad pixel NaN. The
contract (issue 5, item 1): for each output pixel, ``box_filter`` gives

- NaN where its box covers a NaN, or covers both +Inf and -Inf;
- +Inf / -Inf where it covers Inf of one sign only (and no NaN);
- the finite box mean everywhere else (the same value as for the image with the non-finite
  pixels removed);

and gradients are finite wherever the output is. "Covers" means a positive overlap: a box whose
edge only touches a pixel's boundary does not cover it. Radii here are dyadic, so box edges and
overlaps are exact and "touches" versus "covers" is unambiguous.

``sat`` itself keeps IEEE running-sum semantics (documented in its docstring): an entry is
non-finite exactly when its rectangle ``[0, i) x [0, j)`` contains a non-finite pixel.
"""

from __future__ import annotations

import pytest
import torch
from reference import BORDERS, box_filter_ref, box_sample_ref, sat_ref

import torchsat

RADII = (0.0, 0.25, 0.5, 0.75, 1.5, 2.25, 3.0, 40.0)
DTYPES = (torch.float64, torch.float32, torch.float16, torch.bfloat16)
TOL = {torch.float64: 1e-10, torch.float32: 2e-5, torch.float16: 4e-3, torch.bfloat16: 3e-2}


def _poison(x: torch.Tensor, g: torch.Generator, n_nan: int, n_pos: int, n_neg: int) -> torch.Tensor:
    """Copy of ``x`` with NaN, +Inf and -Inf written at random distinct positions."""
    x = x.clone()
    flat = x.view(-1)
    idx = torch.randperm(flat.numel(), generator=g)[: n_nan + n_pos + n_neg]
    flat[idx[:n_nan]] = float("nan")
    flat[idx[n_nan : n_nan + n_pos]] = float("inf")
    flat[idx[n_nan + n_pos :]] = float("-inf")
    return x


def direct_sum_ref(x: torch.Tensor, ry, rx, border: str) -> torch.Tensor:  # noqa: ANN001
    """What direct summation over each box gives, from the finite float64 reference.

    The finite part is the reference on the image with non-finite pixels zeroed; coverage of
    NaN, +Inf and -Inf is the reference applied to their indicator images (positive where the
    box overlaps one).
    """
    xd = x.double()
    finite = torch.where(torch.isfinite(xd), xd, torch.zeros_like(xd))
    out = box_filter_ref(finite, ry, rx, border)

    def covers(mask: torch.Tensor) -> torch.Tensor:
        if not mask.any():
            return torch.zeros(x.shape, dtype=torch.bool)
        return box_filter_ref(mask.double(), ry, rx, border) > 0

    nan = covers(torch.isnan(xd))
    pos = covers(torch.isposinf(xd))
    neg = covers(torch.isneginf(xd))
    out[pos] = float("inf")
    out[neg] = float("-inf")
    out[nan | (pos & neg)] = float("nan")
    return out


def _check(out: torch.Tensor, expected: torch.Tensor, dtype: torch.dtype) -> None:
    got = out.double()
    same_class = (torch.isnan(got) == torch.isnan(expected)) & (torch.isinf(got) == torch.isinf(expected))
    if not same_class.all():
        bad = (~same_class).nonzero()
        first = tuple(bad[0].tolist())
        raise AssertionError(
            f"{len(bad)} of {got.numel()} outputs have the wrong finiteness; first at {first}: "
            f"got {got[first].item()}, direct summation gives {expected[first].item()}"
        )
    torch.testing.assert_close(got, expected, rtol=TOL[dtype], atol=TOL[dtype], equal_nan=True)


@pytest.mark.parametrize("border", BORDERS)
@pytest.mark.parametrize("dtype", DTYPES)
def test_random_nonfinite_pixels_stay_local(border: str, dtype: torch.dtype, gen: torch.Generator) -> None:
    x = torch.rand(1, 2, 11, 13, generator=gen, dtype=torch.float64).to(dtype)
    x = _poison(x, gen, n_nan=3, n_pos=3, n_neg=3)
    for radius in (0.0, 0.5, 1.5, (0.75, 2.25), (3.0, 0.25), 40.0):
        ry, rx = radius if isinstance(radius, tuple) else (radius, radius)
        out = torchsat.box_filter(x, radius, border=border)
        assert out.dtype == dtype and out.shape == x.shape
        _check(out, direct_sum_ref(x, ry, rx, border), dtype)


@pytest.mark.parametrize("border", BORDERS)
def test_per_pixel_radii(border: str, gen: torch.Generator) -> None:
    x = _poison(torch.rand(1, 2, 11, 14, generator=gen, dtype=torch.float64), gen, 2, 2, 2)
    pick = torch.tensor(RADII, dtype=torch.float64)
    ry = pick[torch.randint(0, len(RADII), (1, 2, 11, 14), generator=gen)]
    rx = pick[torch.randint(0, len(RADII) - 1, (1, 1, 11, 14), generator=gen)]
    out = torchsat.box_filter(x, (ry, rx), border=border)
    _check(out, direct_sum_ref(x, ry, rx, border), torch.float64)


@pytest.mark.parametrize("table_dtype", [None, torch.float32])
@pytest.mark.parametrize("offset", [None, 0.5, "mean"])
def test_table_dtype_and_offset(
    table_dtype: torch.dtype | None, offset: float | str | None, gen: torch.Generator
) -> None:
    x = _poison(torch.rand(2, 1, 12, 12, generator=gen), gen, 2, 2, 1)
    out = torchsat.box_filter(x, 1.5, border="normalize", table_dtype=table_dtype, value_offset=offset)
    _check(out, direct_sum_ref(x, 1.5, 1.5, "normalize"), torch.float32)


def test_single_nan_does_not_poison_a_quadrant(gen: torch.Generator) -> None:
    x = torch.rand(1, 1, 20, 20, generator=gen, dtype=torch.float64)
    x[0, 0, 2, 3] = float("nan")
    out = torchsat.box_filter(x, 1.5, border="zero")
    # 3x3 boxes: only the 3x3 neighbourhood of the NaN pixel covers it.
    nan = torch.zeros(20, 20, dtype=torch.bool)
    nan[1:4, 2:5] = True
    assert torch.equal(torch.isnan(out[0, 0]), nan)
    clean = x.clone()
    clean[0, 0, 2, 3] = 0.0
    torch.testing.assert_close(out[0, 0][~nan], box_filter_ref(clean, 1.5, 1.5, "zero")[0, 0][~nan])


def test_inf_minus_inf_only_where_both_are_covered(gen: torch.Generator) -> None:
    x = torch.rand(1, 1, 9, 30, generator=gen, dtype=torch.float64)
    x[0, 0, 4, 5] = float("inf")
    x[0, 0, 4, 9] = float("-inf")
    out = torchsat.box_filter(x, (0.5, 2.5), border="normalize")[0, 0, 4]
    cols = torch.arange(30)
    pos = (cols - 5).abs() <= 2
    neg = (cols - 9).abs() <= 2
    assert torch.isnan(out[pos & neg]).all()  # column 7 sees both
    assert (out[pos & ~neg] == float("inf")).all()
    assert (out[neg & ~pos] == float("-inf")).all()
    assert torch.isfinite(out[~pos & ~neg]).all()
    # Rows that see neither are finite everywhere (in a plain SAT they would be NaN/Inf).
    rest = torchsat.box_filter(x, (0.5, 2.5), border="normalize")[0, 0, 5:]
    assert torch.isfinite(rest).all()


def test_nonfinite_planes_do_not_leak_into_other_planes(gen: torch.Generator) -> None:
    x = torch.rand(3, 4, 8, 8, generator=gen)
    x[1, 2] = float("nan")
    x[2, 0, 0, 0] = float("inf")
    out = torchsat.box_filter(x, 40.0, border="wrap", value_offset="mean")
    assert torch.isnan(out[1, 2]).all()
    assert (out[2, 0] == float("inf")).all()  # a box larger than the image covers the Inf
    mask = torch.ones(3, 4, dtype=torch.bool)
    mask[1, 2] = mask[2, 0] = False
    assert torch.isfinite(out[mask]).all()
    clean = torchsat.box_filter(torch.where(torch.isfinite(x), x, 0.0), 40.0, border="wrap", value_offset="mean")
    torch.testing.assert_close(out[mask], clean[mask])


@pytest.mark.parametrize("border", BORDERS)
def test_gradients_finite_where_output_is(border: str, gen: torch.Generator) -> None:
    shape = (1, 2, 10, 12)
    x0 = _poison(torch.rand(shape, generator=gen, dtype=torch.float64), gen, 2, 1, 1)
    # Radii with box edges strictly inside pixels (no kinks): the derivative w.r.t. a radius
    # involves only pixels the box covers.
    pick = torch.tensor((0.3, 0.75, 1.25, 2.1, 3.8), dtype=torch.float64)
    r0 = pick[torch.randint(0, 5, shape, generator=gen)]

    def run(image: torch.Tensor, keep: torch.Tensor | None = None) -> tuple[torch.Tensor, ...]:
        x = image.clone().requires_grad_()
        r = r0.clone().requires_grad_()
        out = torchsat.box_filter(x, r, border=border)
        if keep is None:
            keep = torch.isfinite(out).detach()
        w = torch.linspace(0.5, 1.5, out.numel(), dtype=out.dtype).reshape(shape)
        loss = torch.where(keep, out * w, torch.zeros_like(out)).sum()
        gx, gr = torch.autograd.grad(loss, (x, r))
        return out.detach(), keep, gx, gr

    out, keep, gx, gr = run(x0)
    assert not keep.all()  # the test covers non-finite outputs
    # The same loss (finite outputs only) on the image with the non-finite pixels zeroed.
    clean_out, _, clean_gx, clean_gr = run(torch.where(torch.isfinite(x0), x0, torch.zeros_like(x0)), keep)
    # The input gradient does not depend on the values: finite everywhere, same as for a clean image.
    assert torch.isfinite(gx).all()
    torch.testing.assert_close(gx, clean_gx, rtol=1e-12, atol=1e-12)
    # The radius gradient of a finite output only involves finite pixels.
    assert torch.isfinite(gr[keep]).all()
    torch.testing.assert_close(gr[keep], clean_gr[keep], rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(out[keep], clean_out[keep], rtol=1e-12, atol=1e-12)


def test_sat_propagates_like_a_running_sum(gen: torch.Generator) -> None:
    """sat's documented behaviour: entry (i, j) is non-finite iff x[:i, :j] holds a non-finite."""
    x = torch.rand(2, 9, 11, generator=gen, dtype=torch.float64)
    x[0, 3, 4] = float("nan")
    x[1, 6, 2] = float("inf")
    x[1, 1, 8] = float("-inf")
    table = torchsat.sat(x)
    bad = ~torch.isfinite(x)
    # A rectangle [0, i) x [0, j) holds a bad pixel iff the int64 table of the indicator is > 0.
    expected_bad = sat_ref(bad) > 0
    assert torch.equal(~torch.isfinite(table), expected_bad)
    assert torch.isnan(table[0, 4:, 5:]).all()
    assert torch.isnan(table[1, 7:, 9:]).all()  # Inf - Inf: both infinities above-left
    assert (table[1, 7:, 3:9] == float("inf")).all()
    ok = ~expected_bad
    torch.testing.assert_close(table[ok], sat_ref(x)[ok])


def test_box_sample_reads_tables_as_they_are(gen: torch.Generator) -> None:
    """box_sample reads a user's table: boxes whose corners lie above/left of a NaN stay exact.

    (Locality for arbitrary boxes needs the counts tables that box_filter builds internally; a
    table from ``sat`` of an image with a NaN pixel is non-finite below and to the right of it.)
    """
    x = torch.rand(1, 1, 12, 16, generator=gen, dtype=torch.float64)
    x[0, 0, 8, 10] = float("nan")
    table = torchsat.sat(x)
    # Box centres (pixels) and half sizes: above the NaN row, left of the NaN column, and over it.
    centres = torch.tensor([[4.0, 3.0], [12.0, 4.5], [5.0, 10.0], [10.5, 8.5]], dtype=torch.float64)
    half = torch.tensor([[2.0, 1.5], [3.0, 2.0], [3.5, 1.0], [1.0, 1.0]], dtype=torch.float64)
    size = torch.tensor([16.0, 12.0], dtype=torch.float64)
    grid = (centres * 2 / size - 1).reshape(1, 1, 4, 2)
    hs = (half * 2 / size).reshape(1, 1, 4, 2)
    out = torchsat.box_sample(table, grid, hs, border="zero")[0, 0, 0]
    clean = torch.where(torch.isnan(x), 0.0, x)
    ref = box_sample_ref(clean, grid, hs, "zero")[0, 0, 0]
    torch.testing.assert_close(out[:3], ref[:3], rtol=1e-12, atol=1e-12)
    assert torch.isnan(out[3])  # the box over the NaN pixel
