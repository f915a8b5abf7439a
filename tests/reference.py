"""Slow, obviously-correct float64 references for torchsat's operators.

Every fast path in torchsat is compared against the functions here. They favour clarity over
speed: summed-area tables are explicit float64/int64 sums, and a box mean is built from per-axis
weight vectors computed cell by cell over the (extended) integer grid, so borders and boxes wider
than the image are right by construction.

Conventions (see the API contract): pixel (i, j) covers [j, j+1) x [i, i+1); a box of radius r
around centre c spans [c - r, c + r] on each axis; r = 0 on an axis selects the pixel containing
the centre on that axis.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import numpy as np
import torch

BORDERS: tuple[str, ...] = ("zeros", "normalize", "replicate", "reflect", "symmetric", "circular")
#: Earlier names of two modes, still accepted.
ALIASES: dict[str, str] = {"zero": "zeros", "wrap": "circular"}

_INTEGER_DTYPES = (torch.uint8, torch.int8, torch.int16, torch.int32, torch.int64, torch.bool)


def sat_ref(x: torch.Tensor) -> torch.Tensor:
    """Padded summed-area table ``S[..., i, j] = x[..., :i, :j].sum()`` in float64 or int64.

    Floating inputs are summed in float64, integer and bool inputs in int64 (exact).

    Args:
        x: tensor of shape (..., H, W).

    Returns:
        Tensor of shape (..., H+1, W+1), float64 (floating input) or int64 (integer input),
        with a zero first row and first column.

    Example:
        >>> sat_ref(torch.tensor([[1, 2], [3, 4]]))
        tensor([[ 0,  0,  0],
                [ 0,  1,  3],
                [ 0,  4, 10]])
    """
    if x.dim() < 2:
        raise ValueError(f"sat_ref: input must have at least 2 dims, got shape {tuple(x.shape)}")
    acc = torch.int64 if x.dtype in _INTEGER_DTYPES else torch.float64
    xs = x.detach().to(device="cpu", dtype=acc)
    *lead, h, w = xs.shape
    out = torch.zeros(*lead, h + 1, w + 1, dtype=acc)
    if xs.numel() > 0:
        out[..., 1:, 1:] = xs.cumsum(-1).cumsum(-2)
    return out


def sat_backward_ref(grad: torch.Tensor) -> torch.Tensor:
    """Adjoint of :func:`sat_ref`: ``g_in[..., i, j] = grad[..., i+1:, j+1:].sum()`` in float64.

    Args:
        grad: gradient w.r.t. the padded table, shape (..., H+1, W+1).

    Returns:
        float64 tensor of shape (..., H, W) (a reverse, suffix-sum SAT of ``grad``).

    Example:
        >>> sat_backward_ref(torch.ones(3, 3))
        tensor([[4., 2.],
                [2., 1.]], dtype=torch.float64)
    """
    g = grad.detach().to(device="cpu", dtype=torch.float64)[..., 1:, 1:]
    return g.flip(-1, -2).cumsum(-1).cumsum(-2).flip(-1, -2)


def _map_index(k: int, n: int, border: str) -> int | None:
    """Source pixel of extended integer cell ``k`` on an axis of length ``n`` (None: dropped)."""
    border = ALIASES.get(border, border)
    if border in ("zeros", "normalize"):
        return k if 0 <= k < n else None
    if border == "replicate":
        return min(max(k, 0), n - 1)
    if border == "symmetric":  # the edge pixel repeated: ... 1 0 | 0 1 ... n-1 | n-1 n-2 ...
        m = k % (2 * n)
        return m if m < n else 2 * n - 1 - m
    if border == "reflect":  # the edge pixel not repeated: ... 2 1 | 0 1 ... n-1 | n-2 ...
        if n == 1:
            return 0
        m = k % (2 * n - 2)
        return m if m < n else 2 * n - 2 - m
    if border == "circular":
        return k % n
    raise ValueError(f"border must be one of {BORDERS}, got {border!r}")


@functools.lru_cache(maxsize=65536)
def _box_weights_1d_cached(lo: float, hi: float, n: int, border: str) -> tuple[tuple[float, ...], float]:
    w = [0.0] * n
    for k in range(math.floor(lo), math.ceil(hi)):
        overlap = min(k + 1.0, hi) - max(float(k), lo)
        if overlap <= 0.0:
            continue
        src = _map_index(k, n, border)
        if src is not None:
            w[src] += overlap
    inside = max(0.0, min(hi, float(n)) - max(lo, 0.0))
    return tuple(w), inside


def box_weights_1d(lo: float, hi: float, n: int, border: str) -> tuple[np.ndarray, float]:
    """Per-source-pixel overlap of the interval [lo, hi] on an axis of ``n`` pixels.

    Iterates over the extended integer cells k = floor(lo) .. ceil(hi) - 1, adds the length of
    [k, k+1) ∩ [lo, hi] to the source pixel that cell k maps to under ``border``: "zeros" and
    "normalize" drop cells outside [0, n); "replicate" clamps k; "symmetric" mirrors with the
    edge pixel repeated (period 2n, numpy's 'symmetric', scipy.ndimage's 'reflect'); "reflect"
    mirrors without it (period 2n - 2, ``F.pad``'s 'reflect', scipy's 'mirror'); "circular" is
    periodic (period n).

    Args:
        lo: left edge of the interval, in pixel coordinates.
        hi: right edge, ``hi >= lo``.
        n: number of pixels on the axis (>= 1).
        border: one of :data:`BORDERS`.

    Returns:
        ``(weights, inside)``: the float64 weight vector of length ``n`` (weights sum to
        ``hi - lo`` for replicate/reflect/wrap, to ``inside`` for zero/normalize) and the length
        of [lo, hi] ∩ [0, n] (the normaliser used by "normalize").

    Example:
        >>> w, inside = box_weights_1d(-1.5, 1.5, 3, "symmetric")
        >>> w.tolist(), inside
        ([2.0, 1.0, 0.0], 1.5)
        >>> box_weights_1d(-1.5, 1.5, 3, "reflect")[0].tolist()
        [1.0, 1.5, 0.5]
        >>> box_weights_1d(-1.5, 1.5, 3, "zeros")[0].tolist()
        [1.0, 0.5, 0.0]
    """
    if border not in BORDERS and border not in ALIASES:
        raise ValueError(f"border must be one of {BORDERS}, got {border!r}")
    if not hi >= lo:
        raise ValueError(f"box_weights_1d: need hi >= lo, got lo={lo}, hi={hi}")
    w, inside = _box_weights_1d_cached(float(lo), float(hi), int(n), border)
    return np.array(w, dtype=np.float64), inside


def _axis_weights(c: float, r: float, n: int, border: str) -> tuple[np.ndarray, float, float]:
    """Weights, normaliser for zero/replicate/reflect/wrap, and inside length for one axis."""
    if r < 0 or math.isnan(r):
        raise ValueError(f"radius must be >= 0, got {r}")
    if r == 0.0 or math.floor(c - r) == math.floor(c + r):
        # The limit r -> 0, and any box inside one cell: the cell containing the centre, weight 1,
        # normaliser 1 (the mean of a box inside one cell is that cell, whatever its length).
        w = np.zeros(n, dtype=np.float64)
        k = math.floor(c)
        src = _map_index(k, n, border)
        if src is not None:
            w[src] = 1.0
        inside = 1.0 if 0 <= k < n else 0.0
        return w, 1.0, inside
    w, inside = box_weights_1d(c - r, c + r, n, border)
    return w, 2.0 * r, inside


def box_mean_ref(image: torch.Tensor | np.ndarray, cy: float, cx: float, ry: float, rx: float, border: str) -> float:
    """Exact area-weighted mean of ``image`` over the box [cx-rx, cx+rx] x [cy-ry, cy+ry].

    Computed as ``wy^T X wx / area`` with the per-axis weights of :func:`box_weights_1d`.
    ``area = (2 ry)(2 rx)``; for "normalize" it is the area of box ∩ image (0 when the box misses
    the image, which gives 0). r = 0 on an axis selects the pixel containing the centre on that
    axis (weight 1, length factor 1).

    Args:
        image: (H, W) image (converted to float64).
        cy: box centre row coordinate, in pixels.
        cx: box centre column coordinate, in pixels.
        ry: half height, in pixels (>= 0).
        rx: half width, in pixels (>= 0).
        border: one of :data:`BORDERS`.

    Returns:
        The box mean as a Python float.

    Example:
        >>> img = torch.arange(6.0).reshape(2, 3)
        >>> box_mean_ref(img, 0.5, 1.5, 0.5, 0.5, "zeros")  # the pixel itself
        1.0
        >>> box_mean_ref(img, 1.0, 1.5, 1.0, 1.5, "zeros")  # the whole image
        2.5
        >>> box_mean_ref(img, 1.5, 0.5, 0.5, 1.0, "normalize")  # (3 * 1 + 4 * 0.5) / 1.5
        3.3333333333333335
    """
    x = image.detach().cpu().double().numpy() if isinstance(image, torch.Tensor) else np.asarray(image)
    x = x.astype(np.float64, copy=False)
    if x.ndim != 2:
        raise ValueError(f"box_mean_ref: image must be (H, W), got shape {x.shape}")
    wy, wx, area = _box_weights(x.shape, cy, cx, ry, rx, border)
    return float(wy @ x @ wx) / area if area > 0 else 0.0


def _box_weights(
    shape: tuple[int, int], cy: float, cx: float, ry: float, rx: float, border: str
) -> tuple[np.ndarray, np.ndarray, float]:
    """(wy, wx, area) of one box on an (H, W) image: its mean is ``wy^T X wx / area`` (0 where
    the area is 0: a normalized box that misses the image)."""
    h, w = shape
    wy, ly, iny = _axis_weights(float(cy), float(ry), h, border)
    wx, lx, inx = _axis_weights(float(cx), float(rx), w, border)
    if border == "normalize":
        area = iny * inx
        return wy, wx, area
    return wy, wx, ly * lx


def _as_radius_array(r: float | torch.Tensor, shape: Sequence[int]) -> np.ndarray:
    if isinstance(r, torch.Tensor):
        return np.broadcast_to(r.detach().cpu().double().numpy(), tuple(shape))
    return np.full(tuple(shape), float(r), dtype=np.float64)


def box_filter_ref(
    input: torch.Tensor,
    ry: float | torch.Tensor,
    rx: float | torch.Tensor,
    border: str = "normalize",
) -> torch.Tensor:
    """Per-pixel box filter: pixel (i, j) becomes the box mean around its centre (i+0.5, j+0.5).

    A pure-Python loop over planes and pixels calling :func:`box_mean_ref` (fine for small
    sizes, say up to 32x32 with a few planes).

    Args:
        input: (..., H, W) tensor (any dtype; computed in float64).
        ry: half height in pixels: a number or a tensor broadcastable to ``input.shape``.
        rx: half width in pixels: a number or a tensor broadcastable to ``input.shape``.
        border: one of :data:`BORDERS`.

    Returns:
        float64 tensor of ``input.shape``.

    Example:
        >>> x = torch.tensor([[1.0, 2.0, 3.0]])
        >>> box_filter_ref(x, 0.5, 1.5, "normalize")
        tensor([[1.5000, 2.0000, 2.5000]], dtype=torch.float64)
        >>> box_filter_ref(x, 0.5, 1.5, "circular")
        tensor([[2., 2., 2.]], dtype=torch.float64)
    """
    x = input.detach().cpu().double()
    shape = tuple(x.shape)
    if len(shape) < 2:
        raise ValueError(f"box_filter_ref: input must be (..., H, W), got shape {shape}")
    ry_a = _as_radius_array(ry, shape)
    rx_a = _as_radius_array(rx, shape)
    h, w = shape[-2:]
    planes = x.reshape(-1, h, w).numpy()
    ry_p = ry_a.reshape(-1, h, w)
    rx_p = rx_a.reshape(-1, h, w)
    out = np.zeros_like(planes)
    for p in range(planes.shape[0]):
        for i in range(h):
            for j in range(w):
                out[p, i, j] = box_mean_ref(planes[p], i + 0.5, j + 0.5, ry_p[p, i, j], rx_p[p, i, j], border)
    return torch.from_numpy(out.reshape(shape))


def box_filter_grad_ref(
    grad: torch.Tensor,
    ry: float | torch.Tensor,
    rx: float | torch.Tensor,
    border: str = "normalize",
) -> torch.Tensor:
    """The image gradient of :func:`box_filter_ref` for the output gradient ``grad``: every
    output pixel's gradient spread over its box with the box's weights (the adjoint, summed
    directly; the same sizes as :func:`box_filter_ref`).

    Args:
        grad: (..., H, W) output gradient (computed in float64).
        ry: half height in pixels: a number or a tensor broadcastable to ``grad.shape``.
        rx: half width in pixels: a number or a tensor broadcastable to ``grad.shape``.
        border: one of :data:`BORDERS`.

    Returns:
        float64 tensor of ``grad.shape``.

    Example:
        >>> g = torch.tensor([[1.0, 0.0, 0.0]])
        >>> box_filter_grad_ref(g, 0.5, 1.5, "normalize")  # the first box: pixels 0 and 1 in the image
        tensor([[0.5000, 0.5000, 0.0000]], dtype=torch.float64)
    """
    g = grad.detach().cpu().double()
    shape = tuple(g.shape)
    if len(shape) < 2:
        raise ValueError(f"box_filter_grad_ref: grad must be (..., H, W), got shape {shape}")
    h, w = shape[-2:]
    planes = g.reshape(-1, h, w).numpy()
    ry_p = _as_radius_array(ry, shape).reshape(-1, h, w)
    rx_p = _as_radius_array(rx, shape).reshape(-1, h, w)
    out = np.zeros_like(planes)
    for p in range(planes.shape[0]):
        for i in range(h):
            for j in range(w):
                wy, wx, area = _box_weights((h, w), i + 0.5, j + 0.5, ry_p[p, i, j], rx_p[p, i, j], border)
                if area > 0:
                    out[p] += np.outer(wy, wx) * (planes[p, i, j] / area)
    return torch.from_numpy(out.reshape(shape))


def image_from_table(table: torch.Tensor) -> torch.Tensor:
    """Recover the image (..., H, W) from a padded table (..., H+1, W+1) by differencing (float64).

    Example:
        >>> x = torch.rand(2, 3, 4, dtype=torch.float64)
        >>> torch.allclose(image_from_table(sat_ref(x)), x)
        True
    """
    t = table.detach().cpu().double()
    return t[..., 1:, 1:] - t[..., :-1, 1:] - t[..., 1:, :-1] + t[..., :-1, :-1]


def box_sample_ref(
    table_or_image: torch.Tensor,
    grid: torch.Tensor,
    half_size: torch.Tensor | float,
    border: str = "zeros",
    *,
    is_table: bool = False,
) -> torch.Tensor:
    """Box means at arbitrary centres, like ``F.grid_sample`` averaging over a box footprint.

    Coordinates follow ``F.grid_sample(align_corners=False)``: x = -1 is the left edge of pixel
    0, x = +1 the right edge of pixel W-1; so the centre in pixels is ``(g + 1) * W / 2`` and the
    half size in pixels ``h * W / 2`` (and likewise with H for y).

    Args:
        table_or_image: (N, C, H, W) image, or with ``is_table=True`` an (N, C, H+1, W+1) padded
            table as returned by ``sat`` (the image is then recovered by differencing).
        grid: (N or 1, Ho, Wo, 2) centres (x, y) in normalised coordinates, one box per position
            for all channels; or (N or 1, K, Ho, Wo, 2), K = C F, per-channel grids: output
            channel k reads channel k // F.
        half_size: number or tensor broadcastable to (N, [K,] Ho, Wo, 2): half sizes (x, y), same
            units.
        border: one of :data:`BORDERS`.
        is_table: whether ``table_or_image`` is a padded table.

    Returns:
        float64 tensor (N, C or K, Ho, Wo).

    Example:
        >>> img = torch.arange(4.0).reshape(1, 1, 2, 2)
        >>> grid = torch.tensor([[[[0.0, 0.0], [0.5, 0.5]]]])  # image centre; centre of pixel (1, 1)
        >>> box_sample_ref(img, grid, 1.0, "zeros")  # 2x2-pixel boxes: whole image; partly outside
        tensor([[[[1.5000, 1.1250]]]], dtype=torch.float64)
    """
    img = image_from_table(table_or_image) if is_table else table_or_image.detach().cpu().double()
    if img.dim() != 4:
        raise ValueError(f"box_sample_ref: expected a 4-D source, got shape {tuple(img.shape)}")
    n, c, h, w = img.shape
    g = grid.detach().cpu().double()
    per_channel = g.dim() == 5
    if g.dim() not in (4, 5) or g.shape[0] not in (n, 1) or g.shape[-1] != 2:
        raise ValueError(f"box_sample_ref: grid must be (N={n}, [K,] Ho, Wo, 2), got {tuple(g.shape)}")
    ho, wo = g.shape[-3:-1]
    k = g.shape[1] if per_channel else c
    if per_channel and (k % c if c else k):
        raise ValueError(f"box_sample_ref: per-channel grid K = {k} is not a multiple of C = {c}")
    f = k // c if per_channel and c else 1
    full = (n, k, ho, wo, 2)
    hs = (
        half_size.detach().cpu().double()
        if isinstance(half_size, torch.Tensor)
        else torch.tensor(float(half_size), dtype=torch.float64)
    )
    # every lookup (n, k, i, j) with its own centre and half size
    if per_channel:
        gn, hs = g.expand(full).numpy(), hs.expand(full).numpy()
    else:
        gn = g.expand(n, ho, wo, 2).unsqueeze(1).expand(full).numpy()
        hs = hs.expand(n, ho, wo, 2).unsqueeze(1).expand(full).numpy()
    x = img.numpy()
    out = np.zeros((n, k, ho, wo), dtype=np.float64)
    for b in range(n):
        for ch in range(k):
            src = x[b, ch // f]
            for i in range(ho):
                for j in range(wo):
                    cx = (gn[b, ch, i, j, 0] + 1.0) * w / 2.0
                    cy = (gn[b, ch, i, j, 1] + 1.0) * h / 2.0
                    rx = hs[b, ch, i, j, 0] * w / 2.0
                    ry = hs[b, ch, i, j, 1] * h / 2.0
                    out[b, ch, i, j] = box_mean_ref(src, cy, cx, ry, rx, border)
    return torch.from_numpy(out)
