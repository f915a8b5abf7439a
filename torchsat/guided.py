"""The guided filter (He, Sun and Tang, *Guided Image Filtering*, ECCV 2010) on torchsat's box filter.

The output is locally a linear function of the guide, ``q = mean(a) * I + mean(b)``, with ``a`` and
``b`` fitted by ridge regression of the input on the guide over every box: edges of the guide
survive, flat regions are smoothed. Every box mean of a step comes from one
:func:`torchsat.box_filter` call over the stacked statistics, so the cost per pixel does not depend
on the radius, the radius may be a per-pixel map, and everything is differentiable (guide, input,
``eps`` and radius).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

from torchsat import _checks, _func
from torchsat.functional import box_filter
from torchsat.ops._common import _lib
from torchsat.ops.guided import FUSED_BORDERS

__all__ = ["guided_filter"]


def _check(guide: Tensor, input: Tensor, eps: float | Tensor, subsample: int) -> None:
    _checks.image(guide, "guide", "guided_filter")
    _checks.image(input, "input", "guided_filter")
    if guide.shape[0] != input.shape[0] or guide.shape[-2:] != input.shape[-2:]:
        _checks.fail(
            "guided_filter",
            f"expected guide and input with the same N, H and W, but got shapes {list(guide.shape)} and "
            f"{list(input.shape)}",
        )
    e = torch.as_tensor(eps)
    if not bool(torch.isfinite(e).all()) or bool((e <= 0).any()):
        _checks.fail("guided_filter", "expected eps to be finite and > 0")
    _checks.count(subsample, "subsample", "guided_filter", what="an integer")


def _solve(cov: list[Tensor], var: list[list[Tensor]], eps: Tensor, cg: int) -> list[Tensor]:
    """``a = (var + eps I)^-1 cov`` per pixel: ``var[i][j]`` ``(N, 1, H, W)``, ``cov[i]`` ``(N, C, H, W)``.

    Entries are kept as separate tensors (split, never indexed out of a stack): the backward of an
    index into a stacked tensor fills a zero tensor of the whole stack for every entry.
    """
    m = [[var[i][j] + eps if i == j else var[i][j] for j in range(cg)] for i in range(cg)]
    if cg == 1:
        return [cov[0] / m[0][0]]
    if cg == 3:  # the adjugate: elementwise, no batched LU over millions of 3 x 3 systems
        # of the matrix over its mean diagonal t (> 0): the determinant neither under- nor overflows
        t = (m[0][0] + m[1][1] + m[2][2]) / 3
        (a, b, cc), (_, d, e), (_, _, f) = ((v / t for v in row) for row in m)
        i00, i01, i02 = d * f - e * e, cc * e - b * f, b * e - cc * d
        i11, i12, i22 = a * f - cc * cc, b * cc - a * e, a * d - b * b
        rdet = 1.0 / (t * (a * i00 + b * i01 + cc * i02))
        inv = ((i00, i01, i02), (i01, i11, i12), (i02, i12, i22))
        return [(inv[i][0] * cov[0] + inv[i][1] * cov[1] + inv[i][2] * cov[2]) * rdet for i in range(3)]
    lhs = torch.stack([torch.cat(row, 1) for row in m], 1).permute(0, 3, 4, 1, 2)  # (N, H, W, cg, cg)
    rhs = torch.stack(cov, 1).permute(0, 3, 4, 1, 2)  # (N, H, W, cg, C)
    return list(torch.linalg.solve(lhs, rhs).permute(0, 3, 4, 1, 2).unbind(1))


def _rowwise(fn, *images: Tensor, also: tuple[Tensor, ...] = ()) -> Tensor:
    """``fn(*images)`` for pixelwise ``fn``: in one call under autograd, else in blocks of rows.

    Blocks of about 2^16 pixels keep every temporary small enough for the allocator to reuse:
    fresh image-sized temporaries cost more in first-touch page faults than in arithmetic. ``also``
    are the other tensors ``fn`` uses (whether they need gradients).
    """
    h, w = images[0].shape[-2:]
    rows = max(1, (1 << 16) // max(w, 1))
    grad = torch.is_grad_enabled() and any(t.requires_grad for t in (*images, *also))
    if grad or h <= rows or torch.compiler.is_compiling():
        return fn(*images)
    first = fn(*(t[..., :rows, :] for t in images))
    out = first.new_empty((*first.shape[:-2], h, w))
    out[..., :rows, :] = first
    for y in range(rows, h, rows):
        out[..., y : y + rows, :] = fn(*(t[..., y : y + rows, :] for t in images))
    return out


def guided_filter(
    guide: Tensor,
    input: Tensor,
    radius: float | Tensor,
    eps: float | Tensor,
    *,
    border: str = "reflect",
    subsample: int = 1,
) -> Tensor:
    r"""Edge-preserving smoothing of ``input`` steered by ``guide`` (He et al.'s guided filter).

    Over every window :math:`\omega_k` the output is a linear function of the guide,
    :math:`q = \bar a_k^\top I + \bar b_k`, with

    .. math::
        a_k = (\Sigma_k + \epsilon U)^{-1} \mathrm{cov}_k(I, p), \qquad
        b_k = \bar p_k - a_k^\top \bar I_k,

    where :math:`\Sigma_k` is the guide's covariance over the window (a variance for a gray guide,
    the 3 x 3 colour covariance for a colour guide) and :math:`\bar a, \bar b` are the window means
    of :math:`a, b`. ``radius`` is He et al.'s: a window of ``(2 r + 1)`` pixels, i.e.
    :func:`torchsat.box_filter` radius ``r + 0.5``; fractional radii and per-pixel maps are exact
    fractional windows. ``kornia.filters.guided_blur(guide, input, 2 r + 1, eps)`` is
    ``guided_filter(guide, input, r, eps)`` (both default to the mirror border without the edge
    pixel, ``"reflect"``).

    Args:
        guide: ``(N, Cg, H, W)`` floating guide: ``Cg = 1`` (gray) or any ``Cg`` (colour, 3 usual);
            ``guide`` may be ``input`` itself.
        input: ``(N, C, H, W)`` floating image to filter (each channel on its own).
        radius: window radius in pixels (He et al.'s ``r``), a number >= 0 or a tensor broadcastable
            to ``(N, 1, H, W)`` (a per-pixel map; it receives gradients). With ``subsample`` it is
            in full-resolution pixels.
        eps: regularisation (> 0), a number or a tensor broadcastable to ``(N, 1, 1, 1)``; larger
            values smooth more (``eps`` ~ the variance below which detail counts as noise).
        border: any :func:`torchsat.box_filter` border.
        subsample: the fast guided filter (He and Sun 2015): ``a`` and ``b`` are fitted on images
            average-pooled by this factor (radius divided by it) and upsampled bilinearly
            (``align_corners=False``) before the last step at full resolution. 1: the exact filter.

    Returns:
        ``(N, C, H, W)`` filtered image, in the promoted dtype of ``guide`` and ``input``.

    Shape:
        - guide: :math:`(N, C_g, H, W)`
        - input: :math:`(N, C, H, W)`
        - output: :math:`(N, C, H, W)`

    Example:
        >>> import torch, torchsat
        >>> step = torch.cat([torch.zeros(1, 1, 8, 4), torch.ones(1, 1, 8, 4)], -1)
        >>> noisy = step + 0.05 * torch.randn(1, 1, 8, 8)
        >>> out = torchsat.guided_filter(step, noisy, 2, 1e-3)          # the step guides the smoothing
        >>> bool((out - step).abs().max() < (noisy - step).abs().max())
        True
        >>> torchsat.guided_filter(step, step, 3, 1e-6).sub(step).abs().max() < 1e-3   # edges survive
        tensor(True)

    Note:
        On the CPU, with a number radius (or a 0-d tensor that needs no gradient), ``Cg`` 1 or 3,
        float32 or float64 (after promotion), the borders ``"reflect"``, ``"symmetric"``,
        ``"normalize"``, ``"zeros"`` and windows inside the image (``floor(radius) + 1 < H, W``),
        fused kernels stream bands of rows and write only the result, forward and backward: O(1)
        per pixel for any radius (3 x 2048² colour, r = 8, 2 threads, an AVX-512 EPYC: about
        0.24 s forward, 0.8 s forward + backward; 19 and 15 times ``kornia.filters.guided_blur``).
        Otherwise two :func:`torchsat.box_filter` calls over stacked channels (``Cg + C +
        Cg (Cg + 1) / 2 + Cg C`` statistics, then ``(Cg + 1) C`` coefficients) and elementwise
        steps, about 3 times slower forward.
    """
    _check(guide, input, eps, subsample)
    dtype = torch.promote_types(guide.dtype, input.dtype)
    guide, input = guide.to(dtype), input.to(dtype)
    r = radius if isinstance(radius, Tensor) else _checks.number(radius, "radius", "guided_filter")
    eps_t = torch.as_tensor(eps, dtype=dtype, device=guide.device)
    eps_t = eps_t.reshape(-1, 1, 1, 1) if eps_t.dim() > 0 else eps_t
    number = _number(r)
    if subsample == 1 and number is not None and _fused(guide, number, eps_t, border):
        eps_n = eps_t.reshape(-1).expand(guide.shape[0]) if eps_t.numel() == 1 else eps_t.reshape(-1)
        return _lib._guided_filter(guide, input, number, eps_n, border)
    return composed(guide, input, r, eps_t, border, subsample)


def _number(r: float | Tensor) -> float | None:
    """The radius as a number where it is one, else None.

    A number, or a 0-d tensor that needs no gradient (nn.GuidedFilter's buffer), finite and >= 0
    (else the composition words the error).
    """
    if not isinstance(r, Tensor):
        return r
    if r.dim() != 0 or r.requires_grad or r.device.type != "cpu":
        return None
    if torch.compiler.is_compiling() or _func.transformed():
        return None
    v = float(r)
    return v if math.isfinite(v) and v >= 0 else None


def _fused(guide: Tensor, r: float, eps: Tensor, border: str) -> bool:
    """Whether the fused CPU kernel applies (torch.func transforms take the composition)."""
    return (
        guide.device.type == "cpu"
        and guide.dtype in (torch.float32, torch.float64)
        and guide.shape[1] in (1, 3)
        and border in FUSED_BORDERS
        and math.floor(r) + 1 < min(guide.shape[-2:])
        and eps.numel() in (1, guide.shape[0])
        and not _func.transformed()
    )


def composed(guide: Tensor, input: Tensor, r: float | Tensor, eps_t: Tensor, border: str, subsample: int = 1) -> Tensor:
    """The guided filter as two :func:`torchsat.box_filter` calls and pointwise steps (any case)."""
    full = guide
    if subsample > 1:
        guide = F.avg_pool2d(guide, subsample, ceil_mode=True)
        input = F.avg_pool2d(input, subsample, ceil_mode=True)
        if isinstance(r, Tensor) and r.dim() >= 2 and r.shape[-2:].numel() > 1:
            r = F.interpolate(
                r.expand(guide.shape[0], 1, *full.shape[-2:]).to(guide.dtype),
                size=guide.shape[-2:],
                mode="bilinear",
                align_corners=False,
            )
        r = r / subsample
    box = r + 0.5
    cg, c = guide.shape[1], input.shape[1]
    pairs = [(i, j) for i in range(cg) for j in range(i, cg)]  # the upper triangle of I I^T
    slot = {p: k for k, p in enumerate(pairs)} | {(j, i): k for k, (i, j) in enumerate(pairs)}
    q = len(pairs)

    def statistics(guide: Tensor, input: Tensor) -> Tensor:
        g = guide.split(1, 1)  # planes (N, 1, H, W); split, not indexing (see _solve)
        gg = [g[i] * g[j] for i, j in pairs]
        gp = [gi * input for gi in g]  # I_i p, (N, C, H, W) each
        return torch.cat([*g, input, *gg, *gp], 1)

    def coefficients(stats: Tensor) -> Tensor:
        parts = stats.split([1] * cg + [c] + [1] * q + [c] * cg, 1)
        mean_i, mean_p = parts[:cg], parts[cg]
        cross = [parts[cg + 1 + k] - mean_i[i] * mean_i[j] for k, (i, j) in enumerate(pairs)]
        var = [[cross[slot[i, j]] for j in range(cg)] for i in range(cg)]
        cov = [m_gp - mi * mean_p for m_gp, mi in zip(parts[cg + 1 + q :], mean_i)]
        a = _solve(cov, var, eps_t, cg)
        b = mean_p - sum(ai * mi for ai, mi in zip(a, mean_i))
        return torch.cat([*a, b], 1)

    def output(coef: Tensor, full: Tensor) -> Tensor:
        *mean_a, mean_b = coef.split(c, 1)
        return sum(ma * fi for ma, fi in zip(mean_a, full.split(1, 1))) + mean_b

    stats = box_filter(_rowwise(statistics, guide, input), box, border=border)
    coef = box_filter(_rowwise(coefficients, stats, also=(eps_t,)), box, border=border)
    if subsample > 1:
        coef = F.interpolate(coef, size=full.shape[-2:], mode="bilinear", align_corners=False)
    return _rowwise(output, coef, full)
