"""The guided filter (He, Sun and Tang, *Guided Image Filtering*, ECCV 2010) on torchsat's box filter.

The output is locally a linear function of the guide, ``q = mean(a) * I + mean(b)``, with ``a`` and
``b`` fitted by ridge regression of the input on the guide over every box: edges of the guide
survive, flat regions are smoothed. Every box mean of a step comes from one
:func:`torchsat.box_filter` call over the stacked statistics, so the cost per pixel does not depend
on the radius, the radius may be a per-pixel map, and everything is differentiable (guide, input,
``eps`` and radius).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from torchsat import _checks
from torchsat.functional import box_filter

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


def _solve(cov: Tensor, var: Tensor, eps: Tensor, c: int) -> Tensor:
    """``a = (var + eps I)^-1 cov`` per pixel: var ``(N, c, c, H, W)``, cov ``(N, c, K, H, W)``."""
    if c == 1:
        return cov / (var + eps)
    eye = torch.eye(c, dtype=var.dtype, device=var.device).view(1, c, c, 1, 1)
    m = var + eps * eye
    if c == 3:  # the adjugate: elementwise, no batched LU over millions of 3 x 3 systems
        a, b, cc = m[:, 0, 0], m[:, 0, 1], m[:, 0, 2]
        d, e, f = m[:, 1, 1], m[:, 1, 2], m[:, 2, 2]
        i00, i01, i02 = d * f - e * e, cc * e - b * f, b * e - cc * d
        i11, i12, i22 = a * f - cc * cc, b * cc - a * e, a * d - b * b
        rdet = 1.0 / (a * i00 + b * i01 + cc * i02)
        inv = [[t.unsqueeze(1) for t in row] for row in ((i00, i01, i02), (i01, i11, i12), (i02, i12, i22))]
        rows = [
            (inv[i][0] * cov[:, 0] + inv[i][1] * cov[:, 1] + inv[i][2] * cov[:, 2]) * rdet.unsqueeze(1)
            for i in range(3)
        ]
        return torch.stack(rows, 1)
    sol = torch.linalg.solve(m.permute(0, 3, 4, 1, 2), cov.permute(0, 3, 4, 1, 2))
    return sol.permute(0, 3, 4, 1, 2)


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
        Two :func:`torchsat.box_filter` calls over stacked channels: ``Cg + C + Cg (Cg + 1) / 2 +
        Cg C`` statistics, then ``(Cg + 1) C`` coefficients (a colour guide and a colour input:
        21, then 12 planes), each O(1) per pixel for any radius; the rest is elementwise (a closed
        form 3 x 3 inverse for colour guides, ``torch.linalg.solve`` for other ``Cg > 1``).
    """
    _check(guide, input, eps, subsample)
    dtype = torch.promote_types(guide.dtype, input.dtype)
    guide, input = guide.to(dtype), input.to(dtype)
    full = guide
    r = radius if isinstance(radius, Tensor) else _checks.number(radius, "radius", "guided_filter")
    if subsample > 1:
        guide = F.avg_pool2d(guide, subsample, ceil_mode=True)
        input = F.avg_pool2d(input, subsample, ceil_mode=True)
        if isinstance(r, Tensor) and r.dim() >= 2 and r.shape[-2:].numel() > 1:
            r = F.interpolate(
                r.expand(guide.shape[0], 1, *full.shape[-2:]).to(dtype),
                size=guide.shape[-2:],
                mode="bilinear",
                align_corners=False,
            )
        r = r / subsample
    box = r + 0.5
    n, cg, h, w = guide.shape
    c = input.shape[1]
    eps_t = torch.as_tensor(eps, dtype=dtype, device=guide.device)
    eps_t = eps_t.reshape(-1, 1, 1, 1, 1) if eps_t.dim() > 0 else eps_t
    pairs = [(i, j) for i in range(cg) for j in range(i, cg)]  # the upper triangle of I I^T
    slot = {p: k for k, p in enumerate(pairs)} | {(j, i): k for k, (i, j) in enumerate(pairs)}
    gg = torch.stack([guide[:, i] * guide[:, j] for i, j in pairs], 1)
    gp = (guide.unsqueeze(2) * input.unsqueeze(1)).flatten(1, 2)  # I_i p_k, (N, Cg * C)
    stats = box_filter(torch.cat([guide, input, gg, gp], 1), box, border=border)
    q = len(pairs)
    mean_i, mean_p = stats[:, :cg], stats[:, cg : cg + c]
    cross = stats[:, cg + c : cg + c + q] - torch.stack([mean_i[:, i] * mean_i[:, j] for i, j in pairs], 1)
    m_gp = stats[:, cg + c + q :].unflatten(1, (cg, c))
    var = torch.stack([cross[:, slot[i, j]] for i in range(cg) for j in range(cg)], 1).unflatten(1, (cg, cg))
    cov = m_gp - mean_i.unsqueeze(2) * mean_p.unsqueeze(1)  # (N, Cg, C, H, W)
    a = _solve(cov, var, eps_t, cg)
    b = mean_p - (a * mean_i.unsqueeze(2)).sum(1)
    coef = box_filter(torch.cat([a.flatten(1, 2), b], 1), box, border=border)
    if subsample > 1:
        coef = F.interpolate(coef, size=full.shape[-2:], mode="bilinear", align_corners=False)
    mean_a, mean_b = coef[:, : cg * c].unflatten(1, (cg, c)), coef[:, cg * c :]
    return (mean_a * full.unsqueeze(2)).sum(1) + mean_b
