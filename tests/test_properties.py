"""Property-based tests (hypothesis) of sat, box_filter and box_sample against tests/reference.py.

Hypothesis draws shapes (0, 1, small primes, and now and then one dimension above 4096), memory
layouts (contiguous, transposed, strided, sliced with a storage offset, stride-0 expanded,
channels-last), dtypes, SIMD paths, algorithms, radii (0, sub-pixel, half-integer, larger than
the image; scalar, pair, per-pixel tensors), box centres (inside and outside the image), borders
and table dtypes/offsets, and compares with the float64 references; gradients are checked with
``gradcheck`` in float64 on tiny inputs drawn the same way.

Profiles (registered in tests/conftest.py, chosen with the ``HYPOTHESIS_PROFILE`` environment
variable):

- ``ci`` (default): derandomised (a fixed seed: the same examples on every run), 40 examples
  per unit. Each test asks for a multiple of that unit (``examples(k)``): 62 units, 2,480 examples in
  this file, which run in well under 90 s on 2 cores.
- ``dev``: random seeds, 300 examples per unit (7.5x more), for local runs::

      HYPOTHESIS_PROFILE=dev .venv/bin/python -m pytest tests/test_properties.py

Input values are drawn with a ``torch.Generator`` seeded by hypothesis, so a failing example
is reproduced exactly from hypothesis' report.
"""

from __future__ import annotations

import math

import pytest
import torch
import torchsat._C as _C
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from reference import BORDERS, box_filter_ref, box_sample_ref, sat_backward_ref, sat_ref

import torchsat

_UNIT = settings.default.max_examples  # 40 under "ci", 300 under "dev"


def examples(k: float) -> settings:
    """Settings asking for ``k`` units of the active profile's example count."""
    return settings(max_examples=max(1, int(k * _UNIT)))


FLOATS = (torch.float16, torch.bfloat16, torch.float32, torch.float64)
INTEGERS = (torch.uint8, torch.int8, torch.int16, torch.int32, torch.int64, torch.bool)
SMALL = (0, 1, 2, 3, 5, 7, 13, 31)
LAYOUTS = ("contiguous", "transposed", "strided", "offset", "expanded", "channels_last")
SIMD = tuple(
    s
    for s in ("scalar", "avx2", "avx512f")
    if ("avx512f", "avx2", "scalar").index(s)
    >= ("avx512f", "avx2", "scalar").index(_C.build_config()["simd_supported"])
)
# Relative accuracy of an output dtype (float64 accumulation unless the table is float32).
EPS = {torch.float16: 2**-11, torch.bfloat16: 2**-8, torch.float32: 2**-24, torch.float64: 2**-53}


@st.composite
def image_shapes(draw: st.DrawFn, max_lead: int = 2, allow_zero: bool = True, long: bool = True) -> tuple:
    """(..., H, W) with 0-2 leading dims; now and then one spatial dim in 4097..4111."""
    sizes = SMALL if allow_zero else SMALL[1:]
    lead = tuple(draw(st.lists(st.sampled_from((0, 1, 2, 3) if allow_zero else (1, 2, 3)), max_size=max_lead)))
    h = draw(st.sampled_from(sizes))
    w = draw(st.sampled_from(sizes))
    if long and draw(st.integers(0, 15)) == 0:  # one example in 16: a long axis
        big = draw(st.sampled_from((4097, 4099, 4111)))
        if draw(st.booleans()):
            h, w = big, min(w, 2) if allow_zero else max(1, min(w, 2))
        else:
            h, w = min(h, 2) if allow_zero else max(1, min(h, 2)), big
        lead = lead[:1]
    return (*lead, h, w)


def make_tensor(shape: tuple, dtype: torch.dtype, layout: str, seed: int) -> torch.Tensor:
    """A tensor of ``shape`` and ``dtype`` with random values stored in ``layout``."""
    g = torch.Generator().manual_seed(seed)

    def fill(s: tuple) -> torch.Tensor:
        if dtype == torch.bool:
            return torch.randint(0, 2, s, generator=g).bool()
        if dtype in INTEGERS:
            lo, hi = {torch.uint8: (0, 256), torch.int8: (-128, 128)}.get(dtype, (-1000, 1000))
            return torch.randint(lo, hi, s, generator=g, dtype=torch.int64).to(dtype)
        return (torch.rand(s, generator=g, dtype=torch.float64) * 2 - 1).to(dtype)

    shape = tuple(shape)
    if layout == "transposed" and len(shape) >= 2:
        return fill((*shape[:-2], shape[-1], shape[-2])).transpose(-1, -2)
    if layout == "strided" and len(shape) >= 1:
        return fill((*shape[:-1], 2 * shape[-1]))[..., ::2]
    if layout == "offset" and len(shape) >= 2:
        return fill((*shape[:-2], shape[-2] + 1, shape[-1] + 2))[..., 1:, 2:]
    if layout == "expanded" and len(shape) >= 1:
        # Stride 0 along the first dimension (a batch, or H for 2-D).
        return fill((1, *shape[1:])).expand(shape)
    if layout == "channels_last" and len(shape) == 4:
        return fill(shape).contiguous(memory_format=torch.channels_last)
    return fill(shape)


def _assert_close_scaled(out: torch.Tensor, ref: torch.Tensor, scale: torch.Tensor, eps: float, k: float) -> None:
    """|out - ref| <= k * eps * (scale + 1) elementwise (scale: the magnitude of the summands)."""
    got = out.double()
    err = (got - ref).abs()
    bound = k * eps * (scale + 1.0)
    bad = ~(err <= bound)
    if bad.any():
        idx = tuple(bad.nonzero()[0].tolist())
        raise AssertionError(
            f"{int(bad.sum())} of {ref.numel()} elements differ; first at {idx}: got {got[idx].item()!r}, "
            f"expected {ref[idx].item()!r}, bound {bound[idx].item():.3g}"
        )


@pytest.fixture
def simd_restore():  # noqa: ANN201
    previous = _C.build_config()["simd"]
    yield
    _C.set_simd(previous)


# ----------------------------------------------------------------------------------- sat
@examples(16)
@given(
    shape=image_shapes(max_lead=2),
    dtype=st.sampled_from(FLOATS + INTEGERS),
    layout=st.sampled_from(LAYOUTS),
    algorithm=st.sampled_from(("auto", "doubling")),
    simd=st.sampled_from(SIMD),
    seed=st.integers(0, 2**31 - 1),
)
def test_sat_matches_reference(
    shape: tuple, dtype: torch.dtype, layout: str, algorithm: str, simd: str, seed: int
) -> None:
    x = make_tensor(shape, dtype, layout, seed)
    previous = _C.set_simd(simd)
    try:
        out = torchsat.sat(x, algorithm=algorithm)
    finally:
        _C.set_simd(previous)
    ref = sat_ref(x)
    assert out.shape == ref.shape
    if dtype in INTEGERS:
        assert out.dtype == torch.int64
        assert torch.equal(out, ref)
        return
    assert out.dtype == (torch.float64 if dtype == torch.float64 else torch.float32)
    _assert_close_scaled(out, ref, sat_ref(x.abs()), EPS[out.dtype], 8 * math.log2(max(shape[-1] * shape[-2], 2)))


@examples(4)
@given(
    shape=image_shapes(max_lead=1),
    dtype=st.sampled_from((torch.float32, torch.float16, torch.uint8, torch.int32, torch.bool)),
    layout=st.sampled_from(LAYOUTS),
    algorithm=st.sampled_from(("auto", "doubling")),
    seed=st.integers(0, 2**31 - 1),
)
def test_sat_float64_output(shape: tuple, dtype: torch.dtype, layout: str, algorithm: str, seed: int) -> None:
    x = make_tensor(shape, dtype, layout, seed)
    out = torchsat.sat(x, dtype=torch.float64, algorithm=algorithm)
    ref = sat_ref(x).double()
    assert out.dtype == torch.float64 and out.shape == ref.shape
    _assert_close_scaled(out, ref, sat_ref(x.double().abs()), EPS[torch.float64], 16)


@examples(4)
@given(
    shape=image_shapes(max_lead=2),
    dtype=st.sampled_from((torch.float32, torch.float64)),
    layout=st.sampled_from(LAYOUTS),
    seed=st.integers(0, 2**31 - 1),
)
def test_sat_backward_matches_reference(shape: tuple, dtype: torch.dtype, layout: str, seed: int) -> None:
    grad_shape = (*shape[:-2], shape[-2] + 1, shape[-1] + 1)
    grad = make_tensor(grad_shape, dtype, layout, seed)
    out = torch.ops.torchsat._sat_backward(grad)
    ref = sat_backward_ref(grad)
    assert out.shape == tuple(shape) and out.dtype == dtype
    _assert_close_scaled(out, ref, sat_backward_ref(grad.abs()), EPS[dtype], 8 * math.log2(max(grad.numel(), 2)))
    # And through autograd: the gradient of <sat(x), grad> w.r.t. x is _sat_backward(grad).
    x = make_tensor(shape, dtype, "contiguous", seed + 1).requires_grad_()
    (gx,) = torch.autograd.grad(torchsat.sat(x), x, grad)
    _assert_close_scaled(gx, ref, sat_backward_ref(grad.abs()), EPS[dtype], 8 * math.log2(max(grad.numel(), 2)))


# ------------------------------------------------------------------------------ box_filter
# Radii in pixels: 0 (the pixel itself), sub-pixel, half-integer (exact pixel boxes), generic and
# larger than the small images.
RADII = st.one_of(
    st.sampled_from((0.0, 0.25, 0.5, 1.0, 1.5, 2.5, 40.0)),
    st.floats(0.25, 9.0, allow_nan=False, allow_infinity=False, width=32),
)


@st.composite
def radius_args(draw: st.DrawFn, shape: tuple, seed: int) -> tuple:
    """A ``radius`` argument for box_filter and the (ry, rx) the reference takes."""
    kind = draw(st.sampled_from(("number", "pair", "tensor", "pair_tensor")))

    def tensor_radius(k: int) -> torch.Tensor:
        # A tensor broadcastable to ``shape``: full, per-row, per-column or per-plane.
        g = torch.Generator().manual_seed(seed + k)
        bshape = list(shape)
        for d in range(len(shape)):
            if draw(st.booleans()):
                bshape[d] = 1
        bshape = bshape[draw(st.integers(0, len(shape))) :] if draw(st.booleans()) else bshape
        lo, hi = draw(st.sampled_from(((0.0, 0.6), (0.25, 3.0), (0.5, 12.0))))
        r = lo + (hi - lo) * torch.rand(bshape, generator=g, dtype=torch.float64)
        if draw(st.booleans()):
            r = r.float()
        return r

    if kind == "number":
        r = draw(RADII)
        return r, r, r
    if kind == "pair":
        ry, rx = draw(RADII), draw(RADII)
        return (ry, rx), ry, rx
    if kind == "tensor":
        r = tensor_radius(0)
        return r, r, r
    ry = tensor_radius(1) if draw(st.booleans()) else draw(RADII)
    rx = tensor_radius(2)
    return (ry, rx), ry, rx


def _box_tolerance(x: torch.Tensor, ry, rx, table_dtype: torch.dtype | None) -> torch.Tensor:  # noqa: ANN001
    """Per-pixel absolute tolerance of box_filter's output (input values in [-1, 1]).

    The box sum is a difference of table entries; an entry carries a rounding error of a few
    ulps of the plane's absolute sum (boxes larger than the image add whole-image sums, at most
    the box's own size), and the difference is divided by the box area (radius 0 counts as one
    pixel on its axis). The output itself is rounded once more to the input dtype.
    """
    shape = x.shape
    table_eps = EPS[table_dtype] if table_dtype is not None else EPS[torch.float64]
    plane_abs = x.double().abs().sum((-2, -1), keepdim=True)

    def length(r) -> torch.Tensor:  # noqa: ANN001
        r = torch.as_tensor(r, dtype=torch.float64).expand(shape)
        return torch.where(r > 0, 2 * r, torch.ones_like(r))

    area = length(ry) * length(rx)
    return 2 * EPS[x.dtype] + 64 * table_eps * (plane_abs / area + 1)


def _assert_within(out: torch.Tensor, ref: torch.Tensor, atol: torch.Tensor, rtol: float) -> None:
    err = (out.double() - ref).abs()
    bound = atol + rtol * ref.abs()
    bad = ~(err <= bound)
    if bad.any():
        idx = tuple(bad.nonzero()[0].tolist())
        raise AssertionError(
            f"{int(bad.sum())} of {ref.numel()} elements differ; first at {idx}: got {out[idx].item()!r}, "
            f"expected {ref[idx].item()!r}, error {err[idx].item():.3g} > bound {bound[idx].item():.3g}"
        )


@examples(16)
@given(
    data=st.data(),
    shape=image_shapes(max_lead=2, allow_zero=True),
    dtype=st.sampled_from(FLOATS),
    layout=st.sampled_from(LAYOUTS),
    border=st.sampled_from(BORDERS),
    table_dtype=st.sampled_from((None, None, torch.float32)),
    offset=st.sampled_from((None, None, 0.5, "mean")),
    seed=st.integers(0, 2**31 - 1),
)
def test_box_filter_matches_reference(
    data: st.DataObject,
    shape: tuple,
    dtype: torch.dtype,
    layout: str,
    border: str,
    table_dtype: torch.dtype | None,
    offset: float | str | None,
    seed: int,
) -> None:
    # The reference is a Python loop over pixels: keep examples small (a long axis: one plane).
    assume(math.prod(shape[:-2]) <= 1 if max(shape[-2:]) > 4096 else math.prod(shape) <= 1500)
    x = make_tensor(shape, dtype, layout, seed)
    radius, ry, rx = data.draw(radius_args(shape, seed))
    out = torchsat.box_filter(x, radius, border=border, table_dtype=table_dtype, value_offset=offset)
    assert out.shape == x.shape and out.dtype == x.dtype
    if x.numel() == 0:
        return
    ref = box_filter_ref(x, ry, rx, border)
    _assert_within(out, ref, _box_tolerance(x, ry, rx, table_dtype), rtol=2 * EPS[dtype])


def _off_kink(r: float) -> float:
    """Move a radius away from the kinks of box_filter (box edges on pixel boundaries)."""
    frac = (r + 0.5) % 1.0
    if frac < 0.05 or frac > 0.95:
        r += 0.1
    return r


@examples(2)
@given(
    data=st.data(),
    shape=st.tuples(
        st.sampled_from((1, 2)),
        st.sampled_from((1, 2)),
        st.sampled_from((1, 2, 3, 5)),
        st.sampled_from((1, 2, 3, 4)),
    ),
    border=st.sampled_from(BORDERS),
    seed=st.integers(0, 2**31 - 1),
)
def test_box_filter_gradcheck(data: st.DataObject, shape: tuple, border: str, seed: int) -> None:
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(shape, generator=g, dtype=torch.float64, requires_grad=True)
    per_pixel = data.draw(st.booleans())
    rshape = shape if per_pixel else (1, 1, 1, 1)
    base = torch.rand(rshape, generator=g, dtype=torch.float64) * 3 + 0.3
    base = base.apply_(_off_kink)
    ry = base.clone().requires_grad_()
    rx = (base.flip(-1).clone() if per_pixel else base + 0.37).apply_(_off_kink).requires_grad_()

    def f(x: torch.Tensor, ry: torch.Tensor, rx: torch.Tensor) -> torch.Tensor:
        return torchsat.box_filter(x, (ry, rx), border=border)

    assert torch.autograd.gradcheck(f, (x, ry, rx), eps=1e-6, atol=1e-6, rtol=1e-5, fast_mode=True)


# ------------------------------------------------------------------------------ box_sample
@st.composite
def box_sample_args(draw: st.DrawFn) -> dict:
    n = draw(st.sampled_from((0, 1, 2)))
    c = draw(st.sampled_from((0, 1, 3)))
    h = draw(st.sampled_from(SMALL[1:]))
    w = draw(st.sampled_from(SMALL[1:]))
    if draw(st.integers(0, 15)) == 0:
        if draw(st.booleans()):
            h, w = draw(st.sampled_from((4097, 4099))), min(w, 2)
        else:
            h, w = min(h, 2), draw(st.sampled_from((4097, 4099)))
        c = min(c, 1)
    ho = draw(st.sampled_from((0, 1, 2, 5)))
    wo = draw(st.sampled_from((1, 3, 4)))
    return dict(n=n, c=c, h=h, w=w, ho=ho, wo=wo)


@examples(16)
@given(
    dims=box_sample_args(),
    dtype=st.sampled_from((torch.float32, torch.float64)),
    table_layout=st.sampled_from(("contiguous", "channels_last", "offset", "transposed")),
    grid_layout=st.sampled_from(("contiguous", "strided", "transposed")),
    half_kind=st.sampled_from(("scalar", "pair", "per_box", "per_box_one", "per_batch")),
    border=st.sampled_from(BORDERS),
    zero_half=st.sampled_from(("none", "none", "x", "y", "both")),
    spread=st.sampled_from((0.2, 1.0, 1.6)),
    seed=st.integers(0, 2**31 - 1),
)
def test_box_sample_matches_reference(
    dims: dict,
    dtype: torch.dtype,
    table_layout: str,
    grid_layout: str,
    half_kind: str,
    border: str,
    zero_half: str,
    spread: float,
    seed: int,
) -> None:
    n, c, h, w, ho, wo = (dims[k] for k in ("n", "c", "h", "w", "ho", "wo"))
    g = torch.Generator().manual_seed(seed)
    image = torch.rand(n, c, h, w, generator=g, dtype=torch.float64) * 2 - 1
    table = torchsat.sat(image.to(dtype))
    if table_layout == "channels_last":
        table = table.contiguous(memory_format=torch.channels_last)
    elif table_layout == "offset":
        big = torch.zeros(n, c, h + 3, w + 4, dtype=dtype)
        big[..., 2:, 3:] = table
        table = big[..., 2:, 3:]
    elif table_layout == "transposed":
        table = table.transpose(-1, -2).contiguous().transpose(-1, -2)
    # Centres in pixels, kept 0.05 px away from pixel boundaries (where a zero half size jumps
    # from one pixel to the next); ``spread`` > 1 puts some boxes partly or wholly outside.
    size = torch.tensor([w, h], dtype=torch.float64)
    cells = torch.rand(n, ho, wo, 2, generator=g, dtype=torch.float64)
    centre_px = (cells * spread + (1 - spread) / 2) * size
    frac = centre_px - centre_px.floor()
    centre_px = centre_px.floor() + 0.05 + 0.9 * frac
    grid64 = centre_px * 2 / size - 1
    # Half sizes (normalised units), from a quarter pixel to larger than the image, in every
    # shape that broadcasts to (N, Ho, Wo, 2); zero on one or both axes now and then.
    hshape = {
        "scalar": (),
        "pair": (2,),
        "per_box": (n, ho, wo, 2),
        "per_box_one": (n, ho, wo, 1),
        "per_batch": (n, 1, 1, 2),
    }[half_kind]
    scale = (0.25, 1.0, 3.0, 20.0)[int(torch.randint(0, 4, (), generator=g))]
    half_px = 0.25 + scale * torch.rand(hshape, generator=g, dtype=torch.float64)
    per_axis = size if hshape and hshape[-1] == 2 else size.max()
    half64 = half_px * 2 / per_axis
    if hshape and hshape[-1] == 2:
        if zero_half in ("x", "both"):
            half64[..., 0] = 0
        if zero_half in ("y", "both"):
            half64[..., 1] = 0
    elif zero_half == "both":
        half64 = torch.zeros_like(half64)
    grid = grid64.to(dtype)
    if grid_layout == "strided":
        big = torch.zeros(n, ho, 2 * wo, 2, dtype=dtype)
        big[:, :, ::2] = grid
        grid = big[:, :, ::2]
    elif grid_layout == "transposed":
        grid = grid.transpose(1, 2).contiguous().transpose(1, 2)
    half = half64.to(dtype)
    out = torchsat.box_sample(table, grid, half, border=border)
    assert out.shape == (n, c, ho, wo) and out.dtype == dtype
    if out.numel() == 0:
        return
    ref = box_sample_ref(image.to(dtype), grid.double(), half.double(), border)
    # Tolerance as for box_filter: a few ulps of the plane's absolute sum (the size of the table
    # entries) divided by the box area in pixels (a zero half size counts as one pixel).
    hb = half.double().expand(n, ho, wo, 2) * size / 2
    area = torch.where(hb > 0, 2 * hb, torch.ones_like(hb)).prod(-1)
    plane_abs = image.abs().sum((-2, -1)).reshape(n, c, 1, 1)
    atol = 2 * EPS[dtype] + 64 * EPS[dtype] * (plane_abs / area.unsqueeze(1) + 1)
    _assert_within(out, ref, atol, rtol=4 * EPS[dtype])


@examples(4)
@given(
    n=st.sampled_from((1, 2)),
    c=st.sampled_from((1, 2)),
    h=st.sampled_from((1, 2, 3, 5)),
    w=st.sampled_from((1, 2, 4)),
    border=st.sampled_from(BORDERS),
    seed=st.integers(0, 2**31 - 1),
)
def test_box_sample_gradcheck(n: int, c: int, h: int, w: int, border: str, seed: int) -> None:
    g = torch.Generator().manual_seed(seed)
    image = torch.rand(n, c, h, w, generator=g, dtype=torch.float64)
    table = torchsat.sat(image).requires_grad_()
    size = torch.tensor([w, h], dtype=torch.float64)
    # Box edges (centre +- half, in pixels) stay >= 0.05 px away from integers, where the
    # bilinear interpolation of the table has kinks: centre k + 0.5 + d, half m + 0.5 + e with
    # d in [0.15, 0.25], e in [0.02, 0.1] put the edges' fractions in [0.05, 0.35].
    k = torch.stack([torch.randint(-1, int(s) + 1, (n, 2, 3), generator=g) for s in (w, h)], -1)
    d = 0.15 + 0.1 * torch.rand(n, 2, 3, 2, generator=g, dtype=torch.float64)
    m = torch.randint(0, 3, (n, 2, 3, 2), generator=g)
    e = 0.02 + 0.08 * torch.rand(n, 2, 3, 2, generator=g, dtype=torch.float64)
    grid = ((k + 0.5 + d) * 2 / size - 1).requires_grad_()
    half_size = ((m + 0.5 + e) * 2 / size).requires_grad_()

    def f(table: torch.Tensor, grid: torch.Tensor, half_size: torch.Tensor) -> torch.Tensor:
        return torchsat.box_sample(table, grid, half_size, border=border)

    assert torch.autograd.gradcheck(f, (table, grid, half_size), eps=1e-7, atol=1e-5, rtol=1e-4, fast_mode=True)
