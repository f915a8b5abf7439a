"""Box convolution (Burkov and Lempitsky 2018): :func:`box_conv2d` and its layer :class:`BoxConv2d`.

Re-exported by :mod:`torchsat.nn`, where users import them from.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

import torchsat
from torchsat import _checks, _func

__all__ = ["BoxConv2d", "box_conv2d"]


def box_conv2d(
    input: Tensor, x_min: Tensor, x_max: Tensor, y_min: Tensor, y_max: Tensor, *, normalized: bool = True
) -> Tensor:
    r"""Box convolution (Burkov and Lempitsky 2018): every channel filtered by its own boxes.

    Channel ``c``, filter ``f`` sums the zero-extended image over rows
    ``[i + x_min[c, f], i + x_max[c, f] + 1]`` and columns ``[j + y_min[c, f], j + y_max[c, f] + 1]``
    around pixel ``(i, j)`` (box-convolutions' convention: ``x`` is the row axis), fractional
    edges exact, divided by the box area ``(x_max - x_min + 1)(y_max - y_min + 1)`` when
    ``normalized``. Differentiable in the image and the four coordinates.

    Args:
        input: ``(N, C, H, W)`` floating image.
        x_min: ``(C, F)`` top edges, rows relative to the pixel (``x_max >= x_min - 1``).
        x_max: ``(C, F)`` bottom edges (the box ends at ``x_max + 1``).
        y_min: ``(C, F)`` left edges, columns relative to the pixel.
        y_max: ``(C, F)`` right edges (the box ends at ``y_max + 1``).
        normalized: box means (True) or box sums (False).

    Returns:
        ``(N, C F, H, W)``: channel ``c F + f`` is channel ``c`` through filter ``f``.

    Shape:
        - input: :math:`(N, C, H, W)`
        - x_min, x_max, y_min, y_max: :math:`(C, F)`
        - output: :math:`(N, C F, H, W)`

    Example:
        >>> x = torch.arange(9.0).reshape(1, 1, 3, 3)
        >>> zero = torch.zeros(1, 1)
        >>> box_conv2d(x, zero - 1, zero + 1, zero - 1, zero + 1, normalized=False)[0, 0, 1, 1]  # 3 x 3 sum
        tensor(36.)

    Note:
        On the CPU (float32 and float64 images) a fused kernel: every output plane is two 1-d
        boxes, rows from one column-prefix table per input channel (shared by its ``F`` filters)
        and columns from a prefix of each row, in float64; O(1) per output pixel for any box
        size, nothing image-sized but the output and one channel's table per thread (8 x 16 x
        256², 4 filters, 2 threads: forward + backward 0.4 times four :func:`torchsat.box_filter`
        calls, peak memory 1.3 times the output). Elsewhere :func:`torchsat.box_sample` with
        per-channel grids on float64 tables, one channel at a time (16 table reads per output
        pixel). Double backward is not supported. A box of size 0 gives its limit when
        ``normalized`` (the pixel under it), 0 otherwise.
    """
    _checks.image(input, "input", "box_conv2d")
    c = input.shape[1]
    for t, name in ((x_min, "x_min"), (x_max, "x_max"), (y_min, "y_min"), (y_max, "y_max")):
        if t.dim() != 2 or t.shape[0] != c or t.shape != x_min.shape:
            raise RuntimeError(
                f"box_conv2d(): expected {name} of shape (C, F) = ({c}, F), the same for all four, "
                f"but got {list(t.shape)}"
            )
    # value checks (skipped while compiling: the kernels then reject a negative or non-finite size);
    # under vmap on every sample at once, the pairs of edges from one stacked tensor
    params = torch.stack((x_min, x_max, y_min, y_max), -1)
    if not torch.compiler.is_compiling():
        for t, name in ((x_min, "x_min"), (x_max, "x_max"), (y_min, "y_min"), (y_max, "y_max")):
            _checks.finite(_func.plain(t), name, "box_conv2d")
        p = _func.plain(params).detach()
        if bool((p[..., 1] - p[..., 0] < -1).any()) or bool((p[..., 3] - p[..., 2] < -1).any()):
            raise RuntimeError("box_conv2d(): expected x_max >= x_min - 1 and y_max >= y_min - 1 (boxes of size >= 0)")
    return _box_conv_sample(input, params, normalized)


# Input channels per box_sample call of box_conv2d: the call's float64 table (cc channels), grid
# ((cc F, H, W, 2), float64) and float64 result exist for one chunk at a time, never for the whole
# input or output.
_BOX_CONV_CHUNK = 1


def _box_conv_boxes(p: Tensor, h: int, w: int) -> tuple[Tensor, Tensor, Tensor]:
    """The per-channel grid, half sizes and areas of the boxes ``p`` at every pixel.

    ``p`` is ``(K, 4)`` float64 ``(x_min, x_max, y_min, y_max)``; the grid is ``(1, K, H, W, 2)``,
    the half sizes ``(1, K, 1, 1, 2)``, the areas ``(K,)``. The box of output ``(i, j)`` covers
    rows ``[i + x_min, i + x_max + 1]`` and columns ``[j + y_min, j + y_max + 1]``.
    """
    x_min, x_max, y_min, y_max = p.unbind(-1)
    rows = torch.arange(h, dtype=p.dtype, device=p.device)
    cols = torch.arange(w, dtype=p.dtype, device=p.device)
    gx = (2.0 * cols + (y_min + y_max + 1.0).unsqueeze(-1)) / w - 1.0  # (K, W) normalised centres
    gy = (2.0 * rows + (x_min + x_max + 1.0).unsqueeze(-1)) / h - 1.0  # (K, H)
    grid = torch.stack(torch.broadcast_tensors(gx.unsqueeze(1), gy.unsqueeze(2)), -1).unsqueeze(0)
    sx, sy = y_max - y_min + 1.0, x_max - x_min + 1.0  # box sizes in pixels
    half = torch.stack((sx / w, sy / h), -1).view(1, -1, 1, 1, 2)
    return grid, half, sx * sy


class _BoxConv(torch.autograd.Function):
    """box_conv2d: per-channel-grid ``box_sample`` calls, each channel's ``F`` filters reading its one table.

    Output channel ``c F + f`` reads table channel ``c``. The work goes in chunks of
    ``_BOX_CONV_CHUNK`` input channels: the chunk's float64 table, grid of box centres and float64
    result exist one chunk at a time. The backward rebuilds each chunk's table and grid, takes the
    image gradient through the table's adjoint per chunk, and sums the grid and half-size gradients
    (``(1, cc F, H, W, 2)``, already summed over the batch by the operator) to the four edges.
    """

    @staticmethod
    def forward(ctx, input: Tensor, params: Tensor, normalized: bool) -> Tensor:
        n, c, h, w = input.shape
        nf = params.shape[1]
        out = input.new_empty((n, c * nf, h, w))
        if out.numel():
            p = params.detach().to(torch.float64)
            for c0 in range(0, c, _BOX_CONV_CHUNK):
                c1 = min(c, c0 + _BOX_CONV_CHUNK)
                grid, half, area = _box_conv_boxes(p[c0:c1].reshape(-1, 4), h, w)
                table = torchsat.sat(input[:, c0:c1], dtype=torch.float64)
                o = torch.ops.torchsat.box_sample(table, grid, half, "zeros")
                if not normalized:
                    o.mul_(area.view(1, -1, 1, 1))
                out[:, c0 * nf : c1 * nf].copy_(o)
        ctx.save_for_backward(input, params)
        ctx.normalized = normalized
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad: Tensor):
        input, params = ctx.saved_tensors
        n, c, h, w = input.shape
        nf = params.shape[1]
        need_input, need_params = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        g_input = torch.zeros_like(input) if need_input else None
        g_params = torch.zeros_like(params) if need_params else None
        if input.numel() == 0 or params.numel() == 0:
            return g_input, g_params, None
        p = params.detach().to(torch.float64)
        mask = [need_input, need_params, need_params]
        for c0 in range(0, c, _BOX_CONV_CHUNK):
            c1 = min(c, c0 + _BOX_CONV_CHUNK)
            pc = p[c0:c1].reshape(-1, 4)
            grid, half, area = _box_conv_boxes(pc, h, w)
            table = torchsat.sat(input[:, c0:c1].detach(), dtype=torch.float64)
            g = grad[:, c0 * nf : c1 * nf]
            if not ctx.normalized:  # out = mean * area
                g = g.to(torch.float64) * area.view(1, -1, 1, 1)
            gt, gg, gh = torch.ops.torchsat._box_sample_backward(g, table, grid, half, "zeros", mask)
            if need_input:
                g_input[:, c0:c1] = torch.ops.torchsat._sat_backward(gt)
            if need_params:
                gx, gy = gg.sum((0, 2, 3)).unbind(-1)  # d/d(normalised centre), (cc F,)
                hx, hy = gh.sum((0, 2, 3)).unbind(-1)  # d/d(normalised half size)
                # centre (2 j + y_min + y_max + 1) / w - 1, half (y_max - y_min + 1) / w; rows alike
                d = torch.stack(((gy - hy) / h, (gy + hy) / h, (gx - hx) / w, (gx + hx) / w), -1)
                if not ctx.normalized:  # + d(area) * sum(grad * mean)
                    mean = torch.ops.torchsat.box_sample(table, grid, half, "zeros")
                    s = (grad[:, c0 * nf : c1 * nf].to(torch.float64) * mean).sum((0, 2, 3))
                    sx, sy = pc[:, 3] - pc[:, 2] + 1.0, pc[:, 1] - pc[:, 0] + 1.0
                    d = d + torch.stack((-sx * s, sx * s, -sy * s, sy * s), -1)
                g_params[c0:c1] = d.view(c1 - c0, nf, 4).to(params.dtype)
        return g_input, g_params, None


def _box_conv_sample(input: Tensor, params: Tensor, normalized: bool):
    """box_conv2d of the four edges stacked as ``(C, F, 4)``.

    The fused CPU kernel for float32 and float64 images, else :class:`_BoxConv`.
    """
    dtype = torch.promote_types(params.dtype, torch.float32)
    if input.device.type == "cpu" and input.dtype in (torch.float32, torch.float64):
        return torch.ops.torchsat._box_conv2d(input, params.to(dtype), normalized)
    return _BoxConv.apply(input, params.to(dtype), normalized)


class BoxConv2d(nn.Module):
    r"""A learnable box-convolution layer (Burkov and Lempitsky 2018; twin of :func:`box_conv2d`).

    Each of the ``in_channels`` input channels is filtered by ``num_filters`` boxes with learnable
    edges ``x_min, x_max, y_min, y_max`` (rows, then columns, relative to the pixel, as in
    box-convolutions), exact for fractional edges; the output has ``in_channels * num_filters``
    channels.

    Args:
        in_channels: input channels ``C``.
        num_filters: boxes per channel ``F``.
        max_size: ``(h, w)``, the initial boxes' scale: centres uniform in ``[-h/4, h/4]`` (rows)
            and ``[-w/4, w/4]`` (columns), sizes uniform in ``[1, h/2]`` and ``[1, w/2]``.
        normalized: box means (True, default) or box sums.

    Shape:
        - Input: :math:`(N, C, H, W)`
        - Output: :math:`(N, C F, H, W)`

    Example:
        >>> import torch
        >>> from torchsat.nn import BoxConv2d
        >>> layer = BoxConv2d(3, 4, (32, 32))
        >>> layer
        BoxConv2d(in_channels=3, num_filters=4, normalized=True)
        >>> layer(torch.rand(2, 3, 32, 32)).shape
        torch.Size([2, 12, 32, 32])

    Note:
        The cost of :func:`box_conv2d`: O(1) per output pixel for any box size.
    """

    def __init__(
        self, in_channels: int, num_filters: int, max_size: tuple[int, int], *, normalized: bool = True
    ) -> None:
        super().__init__()
        for v, name in ((in_channels, "in_channels"), (num_filters, "num_filters")):
            _checks.count(v, name, "BoxConv2d")
        self.in_channels, self.num_filters, self.normalized = in_channels, num_filters, normalized
        h, w = max_size
        shape = (in_channels, num_filters)
        cy, cx = (torch.rand(shape) - 0.5) * (h / 2), (torch.rand(shape) - 0.5) * (w / 2)
        sh, sw = 1 + torch.rand(shape) * max(h / 2 - 1, 0), 1 + torch.rand(shape) * max(w / 2 - 1, 0)
        # a box of size s around centre c spans [c - s/2, c + s/2] = [x_min, x_max + 1]
        self.x_min = nn.Parameter(cy - sh / 2)
        self.x_max = nn.Parameter(cy + sh / 2 - 1)
        self.y_min = nn.Parameter(cx - sw / 2)
        self.y_max = nn.Parameter(cx + sw / 2 - 1)

    def forward(self, input: Tensor) -> Tensor:
        """Return :func:`box_conv2d` of ``input`` with the layer's boxes."""
        return box_conv2d(input, self.x_min, self.x_max, self.y_min, self.y_max, normalized=self.normalized)

    def extra_repr(self) -> str:
        """Channels, filters and normalisation, as shown by ``repr``."""
        return f"in_channels={self.in_channels}, num_filters={self.num_filters}, normalized={self.normalized}"
