"""The public functions: summed-area tables, spatially varying box filters and box lookups.

:func:`sat` builds the padded table, :func:`box_filter` gives every pixel the mean of its own box,
:func:`box_sample` and :func:`box_sample_image` read boxes at arbitrary centres. Each calls one
``torch.ops.torchsat`` operator (autograd, fake kernels and ``torch.func`` rules come with it).
"""

from __future__ import annotations

import warnings

import torch
from torch import Tensor

from torchsat import _checks, _func
from torchsat.ops._common import _check_image_dims

_lib = torch.ops.torchsat


def sat(
    input: Tensor, *, dtype: torch.dtype | None = None, algorithm: str = "auto", out: Tensor | None = None
) -> Tensor:
    r"""Summed-area table (integral image) of the last two dimensions, with a zero first row/column.

    .. math:: S[..., i, j] = \sum_{a < i} \sum_{b < j} \mathrm{input}[..., a, b]

    The padded layout (the one ``cv2.integral`` uses) makes every box lookup branch-free: the sum
    over rows ``[y0, y1)`` and columns ``[x0, x1)`` is ``S[y1, x1] - S[y0, x1] - S[y1, x0] + S[y0, x0]``,
    and ``S`` is the exact integral of the piecewise-constant image at integer corners (its
    bilinear interpolation is the exact integral at real corners). Non-finite inputs propagate as
    in any running sum: a NaN or Inf pixel makes every entry below and to the right of it
    non-finite (``box_filter`` keeps them local; see its documentation).

    Args:
        input: tensor ``(..., H, W)``, any strides. float32/float64 give the same dtype,
            float16/bfloat16 give float32, integers and bool give exact int64 (wrapping on int64
            overflow, as ``torch.cumsum``). float32 tables are accumulated in float64 and rounded
            once, so every entry is within half a float32 step of the exact sum (``"auto"``).
        dtype: a wider output dtype (``torch.float64`` for float32 or integer input), or None.
        algorithm: ``"auto"`` (a work-efficient, cache-blocked SIMD scan; bitwise identical for any
            thread count) or ``"doubling"`` (the paper's recursive doubling: log2(W) passes along
            rows then log2(H) along columns, each adding the value a doubling stride away).
        out: a tensor of the table's dtype to write the table into (resized to its shape if it
            has another one), or None for a new tensor. Not differentiable.

    Returns:
        The table (``out`` itself when given), differentiable to any order with respect to
        floating ``input`` when ``out`` is None.

    Shape:
        - input: :math:`(*, H, W)`
        - output: :math:`(*, H + 1, W + 1)`

    Example:
        >>> x = torch.arange(6.0).reshape(2, 3)
        >>> sat(x)
        tensor([[ 0.,  0.,  0.,  0.],
                [ 0.,  0.,  1.,  3.],
                [ 0.,  3.,  8., 15.]])
        >>> sat(x, algorithm="doubling").equal(sat(x))
        True
        >>> buf = torch.empty(3, 4)
        >>> sat(x, out=buf) is buf
        True

    Note:
        A new table's memory is touched for the first time by the scan, which costs page faults
        (about as much as the scan itself on large tables); a loop that builds tables of the same
        shape again and again saves them with ``out=``.
    """
    if out is None:
        return _lib.sat.default(input, dtype, algorithm)
    if torch.is_grad_enabled() and input.requires_grad:
        raise RuntimeError(
            "sat(): out= does not support automatic differentiation (input requires grad); "
            "call sat(input) instead"
        )
    _lib.sat.out(input, dtype, algorithm, out=out)
    return out


def _as_tensor(value: float | Tensor, name: str, fn: str, like: Tensor, dtype: torch.dtype) -> Tensor:
    """A tensor as is, or a Python number as a 0-d tensor of ``dtype`` on ``like``'s device."""
    if isinstance(value, Tensor):
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise TypeError(f"{fn}(): expected {name} to be a number or a tensor, but got {type(value).__name__}")
    return torch.tensor(float(value), dtype=dtype, device=like.device)


def box_filter(
    input: Tensor,
    radius: float | Tensor | tuple[float | Tensor, float | Tensor],
    *,
    border: str = "normalize",
    normalized: bool = True,
    shift: float | Tensor | tuple[float | Tensor, float | Tensor] | None = None,
    dtype: torch.dtype | None = None,
    table_dtype: torch.dtype | None = None,
    value_offset: float | str | Tensor | None = None,
    offset: float | str | Tensor | None = None,
) -> Tensor:
    r"""Spatially varying box filter: every pixel averaged over its own box, four table reads a box.

    Pixel ``(i, j)`` covers ``[j, j+1) x [i, i+1)``; its box spans ``[j + 0.5 - rx, j + 0.5 + rx]``
    by ``[i + 0.5 - ry, i + 0.5 + ry]`` and the result is the exact area-weighted mean of the
    piecewise-constant image over it, partial pixels included, read from a float64 summed-area
    table built inside the call (the caller never holds it; on the CPU, for per-pixel radii up to
    about 128-224 by SIMD level, and fixed ones of any size, only the table rows a strip of boxes
    reads exist at a time). ``r = 0.5`` is the pixel itself,
    ``r = k + 0.5`` the ``(2k+1)``-pixel box; as ``r -> 0`` the mean tends to the pixel containing
    the centre, and every ``r < 0.5`` (a box inside the pixel) returns exactly that, with zero radius
    gradient. Differentiable in the image, the radii and the shifts; radius gradients are exact
    derivatives of the bilinear table lookups. Non-finite inputs
    stay local: a box is NaN only if it overlaps a NaN (or both infinities), +-Inf if it overlaps
    only infinities of one sign, finite otherwise.

    Args:
        input: floating tensor ``(N, C, H, W)`` or any ``(..., H, W)``.
        radius: box half-size in pixels: a number, a tensor broadcastable to ``input.shape``
            (per pixel, per channel, per batch, ...; the same radius on both axes), or a pair
            ``(ry, rx)`` whose elements are numbers or tensors broadcastable to ``input.shape``.
            Must be finite and >= 0. Tensor radii receive gradients. On the CPU, contiguous
            float32 and float64 maps are read as they are (float32 ones are copied to float64
            only when the call falls back to the image-sized table); other dtypes and strides
            are copied to float64 once per call.
        border: named as PyTorch names them: ``"normalize"`` (mean over the part of the box
            inside the image), ``"zeros"`` (outside counts as 0, divided by the full box area),
            ``"replicate"``, ``"reflect"`` (mirrored without repeating the edge pixel, as
            ``F.pad(mode="reflect")``, numpy's and kornia's ``"reflect"``, cv2's
            ``BORDER_REFLECT_101``), ``"symmetric"`` (mirrored with the edge pixel repeated,
            numpy's ``"symmetric"``, scipy's ``"reflect"``, cv2's ``BORDER_REFLECT``) or
            ``"circular"`` (periodic); ``"zero"`` and ``"wrap"`` are aliases of ``"zeros"`` and
            ``"circular"``. Boxes wider than the image are exact in every mode.
        normalized: True (the default) for box means, False for box sums: the mean times the
            box area ``(2 ry)(2 rx)``, cv2's ``normalize=False`` (under ``"normalize"``, whose
            extension is zero, the sum of the part inside the image).
        shift: the box centre's offset from the pixel centre in pixels, a number, a tensor
            broadcastable to ``input.shape``, or a pair ``(sy, sx)``; None for centred boxes.
            Even box sizes and off-centre anchors are one call: kornia's even kernel ``k`` is
            ``radius=k / 2, shift=0.5``, cv2's ``anchor=a`` is ``shift=k / 2 - a - 0.5``,
            scipy's ``origin=o`` is ``shift=-o`` (odd sizes) or ``-0.5 - o`` (even sizes).
            Shift tensors receive gradients.
        dtype: output dtype for integer (and bool) input: None for float32; any floating dtype.
            Floating input keeps its dtype (``dtype`` must then be None or that dtype).
        table_dtype: internal table dtype for the forward values: None (float64, the default,
            float32-rounding-level results) or ``torch.float32`` (a plain float32 table, for
            precision studies). Gradients always use a float64 table.
        value_offset: the paper's signed storage: a number ``c`` subtracted from the values before
            summing and added back after, ``"mean"`` for the per-plane mean, a tensor broadcastable
            to ``input.shape[:-2] + (1, 1)``, or None.
        offset: the former name of ``value_offset`` (deprecated: it reads as a box offset).

    Returns:
        The filtered image, same shape and dtype as ``input`` (integer input: float32 or ``dtype``).

    Shape:
        - input: :math:`(*, H, W)`
        - radius: a number, :math:`(*, H, W)`-broadcastable, or a pair of those
        - shift: as radius
        - output: :math:`(*, H, W)`

    Example:
        >>> x = torch.tensor([[0.0, 3.0, 6.0]])
        >>> box_filter(x, (0.5, 1.5))
        tensor([[1.5000, 3.0000, 4.5000]])
        >>> r = torch.full((1, 3), 1.5, requires_grad=True)
        >>> box_filter(x, (0.5, r), border="zeros").sum().backward()
        >>> r.grad.shape
        torch.Size([1, 3])
        >>> box_filter(x, (0.5, 1.5), border="zeros", normalized=False)   # box sums
        tensor([[3., 9., 9.]])
        >>> box_filter(x, (0.5, 1.0), shift=(0.0, 0.5), border="replicate")  # an even 2-pixel box
        tensor([[1.5000, 4.5000, 6.0000]])
        >>> box_filter(torch.tensor([[0, 255, 255]], dtype=torch.uint8), (0.5, 1.5))
        tensor([[127.5000, 170.0000, 255.0000]])

    Note:
        O(1) per pixel whatever the box size, forward and backward (the image gradient is a
        scatter onto box corners and a reverse SAT). Random per-pixel radii in the hundreds
        read table cells far apart, and cache misses make them 2-3.5x slower per pixel than
        r <= 31, forward and forward+backward; a fixed radius costs about the same at any size
        (``docs/design/box_filter.md``). When a radius map that varies over ``H`` or
        ``W`` requires a gradient (grad mode on, default table), the forward pass also computes
        ``d(output)/d(radius)`` from the table cells it reads anyway
        (``torch.ops.torchsat._box_filter_with_derivs``) and keeps it for the backward pass, which
        then needs no second pass over a table: about 1.5x faster forward+backward, for one extra
        input-sized buffer (float32 for float32 input, float64 for float64) per radius map until
        the backward pass (one for an isotropic radius tensor, two for a pair of maps).
        ``torch.ops.torchsat.box_filter`` itself recomputes in the backward pass and keeps no
        such buffer. Measured times per SIMD level: ``docs/benchmarks.md``.
        Integer input is read as float64, an input-sized copy: its table sums are exact below
        2**53, and the output is within one float64 rounding of the exact mean (or sum). A
        ``shift`` takes :func:`box_sample_image`'s path: a float64 table and a float64 grid of box
        centres, 24 bytes a pixel, and no fused fast path; the same boxes without a shift cost a
        fraction of that. On CUDA, MPS and XPU tensors the operator runs as ATen ops
        (``docs/devices.md``): its peak memory is the table (8 bytes per pixel and plane; float32
        on MPS), the output and about 20 MiB of per-chunk temporaries, whatever the image size.
    """
    if offset is not None:
        if value_offset is not None:
            raise TypeError("box_filter(): got both value_offset and its deprecated name offset")
        warnings.warn(
            "box_filter(): offset= is deprecated, use value_offset= (the same meaning)", FutureWarning, stacklevel=2
        )
        value_offset = offset
    input, out_dtype = _checked_filter_input(input, dtype)
    ry, rx = _radius_pair(radius, "radius", input)
    if not normalized and border == "normalize":
        border = "zeros"  # the same extension (zero); only the divisor differed
    if shift is not None:
        sy, sx = _radius_pair(shift, "shift", input)
        out = _shifted_box_filter(input, ry, rx, sy, sx, border)
    else:
        out = _box_filter_centred(input, ry, rx, border, table_dtype, value_offset)
    if not normalized:
        out = out * ((2.0 * ry) * (2.0 * rx)).to(out.dtype)
    return out if out_dtype is None else out.to(out_dtype)


def _radius_pair(value, name: str, input: Tensor) -> tuple[Tensor, Tensor]:
    """``(y, x)`` tensors from a number, a tensor or a pair of those (the radius and shift rule)."""
    if isinstance(value, (tuple, list)):
        y, x = f"{name[0]}y", f"{name[0]}x"  # (ry, rx), (sy, sx)
        if len(value) != 2:
            _checks.fail(
                "box_filter",
                f"expected {name} as a number, a tensor or a pair ({y}, {x}), but got a sequence of length "
                f"{len(value)}",
            )
        return (
            _as_tensor(value[0], f"{name}[0] ({y})", "box_filter", input, torch.float64),
            _as_tensor(value[1], f"{name}[1] ({x})", "box_filter", input, torch.float64),
        )
    t = _as_tensor(value, name, "box_filter", input, torch.float64)
    return t, t


def _checked_filter_input(input: Tensor, dtype: torch.dtype | None) -> tuple[Tensor, torch.dtype | None]:
    """Integer input as float64 and the output dtype it gets (None: keep the input's)."""
    if dtype is not None and not (isinstance(dtype, torch.dtype) and dtype.is_floating_point):
        raise TypeError(f"box_filter(): expected dtype to be None or a floating dtype, but got {dtype}")
    if input.dtype.is_floating_point:
        if dtype is not None and dtype != input.dtype:
            raise TypeError(
                f"box_filter(): dtype={dtype} is for integer input; floating input keeps its dtype ({input.dtype})"
            )
        return input, None
    if input.dtype.is_complex:
        return input, None  # the operator's own error names the dtype
    return input.to(torch.float64), dtype or torch.float32


def _shifted_box_filter(input: Tensor, ry: Tensor, rx: Tensor, sy: Tensor, sx: Tensor, border: str) -> Tensor:
    """Boxes centred at ``(i + 0.5 + sy, j + 0.5 + sx)``, read by box_sample_image (grid units)."""
    _check_image_dims(input, "box_filter")
    for t, name, nonneg in ((ry, "radius_y", True), (rx, "radius_x", True), (sy, "shift", False), (sx, "shift", False)):
        want = "finite and >= 0" if nonneg else "finite"
        _checks.floating(t, name, "box_filter")
        if not bool(torch.isfinite(t.detach()).all()):
            raise RuntimeError(f"box_filter(): expected {name} to be {want}, but it contains NaN or Inf")
        if nonneg and t.numel() and float(t.detach().min()) < 0:
            low = float(t.detach().min())
            raise RuntimeError(f"box_filter(): expected {name} to be {want}, but got a minimum of {low}")
    shape = input.shape
    h, w = shape[-2:]
    planes = input.reshape(-1, 1, h, w)
    p = planes.shape[0]
    dev = input.device
    cy = torch.arange(h, dtype=torch.float64, device=dev).view(h, 1) + 0.5
    cx = torch.arange(w, dtype=torch.float64, device=dev).view(1, w) + 0.5

    def per_plane(t: Tensor) -> Tensor:
        return t.to(torch.float64).expand(shape).reshape(p, h, w)

    gx = (cx + per_plane(sx)) * (2.0 / w) - 1.0
    gy = (cy + per_plane(sy)) * (2.0 / h) - 1.0
    grid = torch.stack([gx, gy], -1)
    half = torch.stack([per_plane(rx) * (2.0 / w), per_plane(ry) * (2.0 / h)], -1)
    out = box_sample_image(planes, grid, half, border=border)
    return out.reshape(shape).to(input.dtype)


def _box_filter_centred(
    input: Tensor, ry: Tensor, rx: Tensor, border: str, table_dtype: torch.dtype | None, offset
) -> Tensor:
    off: Tensor | None
    if offset is None:
        off = None
    elif isinstance(offset, str):
        if offset != "mean":
            _checks.fail(
                "box_filter", f"expected value_offset to be None, a number, 'mean' or a tensor, but got '{offset}'"
            )
        # Any finite constant is exact; the plane mean keeps the sums smallest. Non-finite values
        # count as 0 here (they are handled separately by the kernel).
        x64 = input.detach().to(torch.float64)
        off = torch.where(torch.isfinite(x64), x64, 0.0).mean(dim=(-2, -1), keepdim=True).nan_to_num(0.0)
    elif isinstance(offset, Tensor):
        off = offset.detach()
    elif isinstance(offset, (int, float)) and not isinstance(offset, bool):
        off = torch.tensor(float(offset), dtype=torch.float64, device=input.device)
    else:
        raise TypeError(
            "box_filter(): expected value_offset to be None, a number, 'mean' or a tensor, but got "
            f"{type(offset).__name__}"
        )
    if off is None and table_dtype is None and torch.is_grad_enabled() and _per_pixel_radius_grad(ry, rx):
        # a training step: the forward also returns d(output)/d(radius), read from the same table
        # cells, so that the backward does not read the table again
        out = _lib._box_filter_with_derivs(input, ry, None if rx is ry else rx, border)[0]
    else:
        out = _lib.box_filter(input, ry, rx, border, table_dtype, off)
    # the operators keep the memory format: a channels-last image gives a channels-last result
    return out


def _per_pixel_radius_grad(ry: Tensor, rx: Tensor) -> bool:
    """Whether a radius map that varies over H or W wants a gradient."""
    return any(r.requires_grad and r.dim() >= 1 and r.shape[-2:].numel() > 1 for r in (ry, rx))


def box_sample(table: Tensor, grid: Tensor, half_size: Tensor | float, *, border: str = "zeros") -> Tensor:
    r"""Box-filtered lookups from a summed-area table at arbitrary centres (the paper's lookup).

    Like :func:`torch.nn.functional.grid_sample`, but each output averages the image over an
    axis-aligned box instead of interpolating a point. Centres and half sizes use
    ``grid_sample``'s normalised coordinates with ``align_corners=False``: ``x = -1`` is the left
    edge of pixel 0 and ``x = +1`` the right edge of pixel ``W - 1``, so a half size ``h`` in x
    spans ``h * W / 2`` pixels. The box mean is exact for real-valued edges (bilinear reads of the
    table), and differentiable in the table, the centres and the half sizes. A box inside one pixel
    on an axis (a half size of 0 included) returns that pixel on that axis, with zero gradients
    there; a centre that is NaN gives NaN. The table
    is a running sum, so a NaN or Inf in the image makes every table entry below and to the right
    of it non-finite; use :func:`box_sample_image` for lookups that keep non-finite pixels local.

    Per-channel grids: a grid ``(N, K, Ho, Wo, 2)`` with ``K = C F`` gives every channel ``F`` boxes
    of its own per position, all read from that channel's table: output channel ``k`` reads table
    channel ``k // F`` (``K = C``: one grid per channel). A grid of batch size 1 is shared by the
    batch (its gradient is summed over the batch, and never expanded to it).

    Args:
        table: ``(N, C, H+1, W+1)`` float32/float64 table from :func:`sat` (use
            ``dtype=torch.float64`` for large or HDR images).
        grid: ``(N, Ho, Wo, 2)`` box centres ``(x, y)``, one box per position for all channels;
            or ``(N, K, Ho, Wo, 2)`` per-channel grids, ``K`` a multiple of ``C``. Batch size
            ``N`` or 1.
        half_size: half widths ``(hx, hy)``, a number or a tensor broadcastable to
            ``(N, Ho, Wo, 2)`` (``(N, K, Ho, Wo, 2)`` with per-channel grids), finite and >= 0,
            same dtype as ``grid``.
        border: ``"zeros"``, ``"normalize"``, ``"replicate"``, ``"reflect"``, ``"symmetric"`` or
            ``"circular"`` (see :func:`box_filter`).

    Returns:
        ``(N, C, Ho, Wo)`` box means (``(N, K, Ho, Wo)`` with per-channel grids), dtype of ``table``.

    Shape:
        - table: :math:`(N, C, H + 1, W + 1)`
        - grid: :math:`(N, H_o, W_o, 2)` or :math:`(N, K, H_o, W_o, 2)`, :math:`K = C F`
        - half_size: broadcastable to :math:`(N, H_o, W_o, 2)` or :math:`(N, K, H_o, W_o, 2)`
        - output: :math:`(N, C, H_o, W_o)` or :math:`(N, K, H_o, W_o)`

    Example:
        >>> img = torch.arange(16.0).reshape(1, 1, 4, 4)
        >>> table = sat(img, dtype=torch.float64)
        >>> centre = torch.zeros(1, 1, 1, 2, dtype=torch.float64)       # the image centre
        >>> box_sample(table, centre, 1.0)                              # the whole image
        tensor([[[[7.5000]]]], dtype=torch.float64)
        >>> box_sample(table, centre, 0.25)                             # the central 2x2 pixels
        tensor([[[[7.5000]]]], dtype=torch.float64)
        >>> two = torch.tensor([[[[[-0.5, -0.5]]], [[[0.5, 0.5]]]]], dtype=torch.float64)  # (1, 2, 1, 1, 2)
        >>> box_sample(table, two, 0.5).flatten()                       # two boxes of channel 0
        tensor([ 2.5000, 12.5000], dtype=torch.float64)

    Note:
        Per lookup: 16 table reads inside the image (up to 64 at borders), whatever the box size;
        with one grid for all channels the box is set up once per position. The backward
        scatters onto the same cells, a table-sized gradient.
    """
    return _lib.box_sample(table, grid, _as_tensor(half_size, "half_size", "box_sample", grid, grid.dtype), border)


def box_sample_image(input: Tensor, grid: Tensor, half_size: Tensor | float, *, border: str = "zeros") -> Tensor:
    r"""Box-filtered lookups straight from an image, with non-finite values kept local.

    Builds the float64 table of ``input`` and calls :func:`box_sample`. A table is a running sum,
    so one NaN or Inf pixel makes every entry below and to the right of it non-finite, and
    ``box_sample`` on such a table returns NaN for boxes that never touch the bad pixel. This
    function instead gives, for every box, what direct summation over the box would: NaN if the
    box overlaps a NaN (or both +Inf and -Inf), +-Inf if it overlaps only infinities of one sign,
    the finite mean otherwise (finite values are summed with the non-finite ones zeroed, which are
    counted in tables of their own). With a finite input it costs one check.

    Args:
        input: ``(N, C, H, W)`` floating image.
        grid: ``(N, Ho, Wo, 2)`` box centres ``(x, y)`` (``grid_sample`` convention,
            ``align_corners=False``).
        half_size: half sizes broadcastable to ``(N, Ho, Wo, 2)``, same units.
        border: as in :func:`box_sample`.

    Returns:
        ``(N, C, Ho, Wo)`` box means in float64 (cast them as you need).

    Shape:
        - input: :math:`(N, C, H, W)`
        - grid: :math:`(N, H_o, W_o, 2)`
        - output: :math:`(N, C, H_o, W_o)`

    Example:
        >>> img = torch.ones(1, 1, 4, 4)
        >>> img[0, 0, 0, 0] = float("nan")
        >>> grid = torch.tensor([[[[-0.75, -0.75], [0.75, 0.75]]]], dtype=torch.float64)
        >>> box_sample_image(img, grid, 0.2).isnan()  # only the box over the NaN pixel is NaN
        tensor([[[[ True, False]]]])

    Note:
        A finiteness check, one float64 table of the image (8 bytes per pixel and channel) and one
        :func:`box_sample`. An image with non-finite values, or any image under
        ``torch.compile``, costs three more tables and lookups (NaN, +Inf and -Inf indicators).
    """
    half_size = _as_tensor(half_size, "half_size", "box_sample_image", grid, grid.dtype)
    _checks.image(input, "input", "box_sample_image")
    compiling = torch.compiler.is_compiling()
    # (under torch.func, the check reads all vmapped samples at once)
    if not compiling and bool(torch.isfinite(_func.plain(input)).all()):
        return _lib.box_sample(sat(input, dtype=torch.float64), grid, half_size, border)
    finite = torch.isfinite(input)
    clean = torch.where(finite, input, torch.zeros((), dtype=input.dtype, device=input.device))
    value = _lib.box_sample(sat(clean, dtype=torch.float64), grid, half_size, border)

    # Box means of indicator images: > 0 exactly when the box overlaps such a pixel (up to rounding).
    def covered(mask: Tensor) -> Tensor:
        mean = _lib.box_sample(sat(mask, dtype=torch.float64), grid.detach(), half_size.detach(), "zeros")
        return mean > 1e-10

    nan = covered(torch.isnan(input))
    pos = covered(torch.isposinf(input))
    neg = covered(torch.isneginf(input))
    inf = torch.tensor(float("inf"), dtype=value.dtype, device=value.device)
    out = torch.where(pos, inf, value)
    out = torch.where(neg, -inf, out)
    return torch.where(nan | (pos & neg), torch.full_like(value, float("nan")), out)
