"""Shading helpers: roughness to exponent, reflection, rendering a normal map."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

from torchsat import _checks, _func
from torchsat.envmap._common import (
    DEFAULT_KERNEL,
    DEFAULT_MARGIN,
    _check_directions,
    _check_finite_directions,
    _check_kernel,
    _check_same_device,
    _checked_lookup_args,
    _roughness_exponent,
    _roughness_tensor,
)
from torchsat.envmap.lookup import _glossy_lookup


def roughness_to_exponent(roughness: Tensor | float, model: str = "beckmann", *, cutoff: float = 0.9) -> Tensor:
    r"""Convert a microfacet roughness ``α`` to the exponent of the Phong lobe around ``R``.

    ``beckmann``: Walter et al. (2007) give the half-vector Phong exponent ``2 / α² - 2``; a
    half-vector deviation ``θ`` turns the reflected direction by about ``2 θ``, so the lobe around
    the reflection vector (what :func:`glossy_lookup` filters) has ``n = 1 / (2 α²) - 1 / 2``
    (clamped at 0). ``ggx``: the GGX slope distribution has no finite variance, so it is matched
    to the Beckmann roughness with the same second moment of the slopes inside the disc that holds
    the fraction ``cutoff`` of the microfacets: ``α_B² = α² (-ln(1 - q) - q) / q`` with
    ``q = cutoff`` (``α_B ≈ 1.248 α`` for the default 0.9), then the Beckmann rule. Only the lobe
    width is matched (no Fresnel, shadowing or cosine factor). For the "perceptual" roughness
    ``r`` of Disney / Unreal materials, pass ``α = r²``.

    Args:
        roughness: microfacet roughness ``α > 0``.
        model: ``"beckmann"`` or ``"ggx"``.
        cutoff: GGX mass fraction ``q`` in ``(0, 1)`` kept for the variance match.

    Returns:
        Phong exponents (a tensor, float dtype of ``roughness`` or the default dtype).

    Example:
        >>> roughness_to_exponent(torch.tensor([0.05, 0.5]))
        tensor([199.5000,   1.5000])

    Note:
        Elementwise.
    """
    fn = "roughness_to_exponent"
    a = _roughness_tensor(roughness, None, fn, finite=False)
    if model == "ggx":
        q = _check_cutoff(cutoff, fn)
        a = a * math.sqrt((-math.log1p(-q) - q) / q)
    else:
        _checks.choice(model, ("beckmann", "ggx"), "model", fn)
    return (0.5 / (a * a) - 0.5).clamp(min=0.0)


def _check_cutoff(cutoff: float, fn: str) -> float:
    try:
        q = float(cutoff)
    except (TypeError, ValueError):
        _checks.fail_type(fn, f"expected cutoff to be a number in (0, 1), but got {type(cutoff).__name__}")
    if not 0 < q < 1:
        _checks.fail(fn, f"expected cutoff to be a number in (0, 1), but got {cutoff}")
    return q


def reflect(view: Tensor, normal: Tensor) -> Tensor:
    r"""Mirror-reflect viewing directions about normals: ``R = v - 2 (v · n) n`` (unit vectors).

    ``view`` points from the eye toward the surface; both inputs are normalised first (so normal
    maps need not be unit length, and gradients flow through the normalisation).

    Args:
        view: viewing directions.
        normal: surface normals, broadcastable with ``view``.

    Returns:
        Unit reflection directions.

    Shape:
        - view, normal: broadcastable :math:`(..., 3)`
        - output: the broadcast shape

    Example:
        >>> reflect(torch.tensor([1.0, -1.0, 0.0]), torch.tensor([0.0, 2.0, 0.0]))
        tensor([0.7071, 0.7071, 0.0000])

    Note:
        Elementwise: a dot product and a multiply-add per direction.
    """
    fn = "reflect"
    _check_directions("view", view, fn)
    _check_directions("normal", normal, fn)
    _check_same_device("view", view, "normal", normal, fn)
    try:
        torch.broadcast_shapes(view.shape, normal.shape)
    except RuntimeError:
        _checks.fail(
            fn, f"expected view and normal of broadcastable shapes, but got {list(view.shape)} and {list(normal.shape)}"
        )
    v = F.normalize(view, dim=-1, eps=1e-30)
    # v - 2 (v . n) n / |n|^2: the same as with a normalised n, in fewer passes over the pixels
    n2 = (normal * normal).sum(-1, keepdim=True).clamp(min=1e-60)
    return torch.addcmul(v, (v * normal).sum(-1, keepdim=True) * (-2.0 / n2), normal)


def render_glossy(
    faces: Tensor,
    normals: Tensor,
    view_dirs: Tensor,
    exponent: Tensor | float | None = None,
    *,
    margin: float = DEFAULT_MARGIN,
    boxes: int | None = None,
    kernel: str = DEFAULT_KERNEL,
    lobe: str = "phong",
    roughness: Tensor | float | None = None,
) -> Tensor:
    r"""Render glossy reflections of the environment on surfaces given per pixel by their normals.

    ``glossy_lookup(faces, reflect(view_dirs, normals), exponent)``: one SAT rebuild of both faces
    and one lookup per pixel (a tent by default; see :func:`glossy_lookup` for ``kernel``,
    ``boxes``, ``lobe`` and ``roughness``). The reflection is computed inside the lookup operator (the same
    arithmetic as :func:`reflect`, and its adjoint for the normals), unless ``view_dirs`` requires
    a gradient: then :func:`reflect` runs as tensor ops first.
    Differentiable with respect to ``faces``, ``normals`` (e.g. a normal map), ``exponent`` (per
    pixel; use :func:`roughness_to_exponent` for a roughness) and ``view_dirs``.

    Args:
        faces: dual-paraboloid environment.
        normals: surface normal per pixel.
        view_dirs: eye-to-surface directions, broadcastable to ``normals``.
        exponent: Phong exponents, broadcastable to ``(N, H, W)`` (``lobe="phong"``).
        margin: the margin the faces were made with.
        boxes: concentric kernels per lookup (see :func:`glossy_lookup`).
        kernel: ``"tent"`` or ``"box"``.
        lobe: ``"phong"``, ``"ggx"`` or ``"beckmann"``.
        roughness: microfacet roughness ``α > 0``, broadcastable to ``(N, H, W)`` (GGX, Beckmann).

    Returns:
        Reflected radiance image, dtype of ``faces``.

    Shape:
        - faces: :math:`(N, 2, C, S, S)`
        - normals: :math:`(N, H, W, 3)`
        - output: :math:`(N, C, H, W)`

    Example:
        >>> faces = torch.rand(1, 2, 3, 16, 16)
        >>> normals = torch.randn(1, 4, 5, 3)
        >>> view = torch.tensor([0.0, 0.0, -1.0])
        >>> render_glossy(faces, normals, view, 100.0).shape
        torch.Size([1, 3, 4, 5])

    Note:
        One glossy_lookup operator call (the table rebuild included) per frame. A 512² frame from
        two 256² three-channel faces (benchmarks/bench_glossy.py): forward 11.8 ms at the avx2 level
        and 24.8 ms at scalar, forward+backward 39.9 ms and 102 ms, on 2 cores of an AMD EPYC (2
        threads, docs/benchmarks.md).
    """
    fn = "render_glossy"
    _check_directions("normals", normals, fn)
    if normals.ndim != 4:
        _checks.fail(fn, f"expected normals of shape (N, H, W, 3), but got {list(normals.shape)}")
    _check_directions("view_dirs", view_dirs, fn)
    _check_same_device("normals", normals, "view_dirs", view_dirs, fn)
    try:
        shape = torch.broadcast_shapes(view_dirs.shape, normals.shape)
    except RuntimeError:
        shape = None
    if shape != normals.shape:
        _checks.fail(
            fn,
            f"expected view_dirs broadcastable to the shape of normals {list(normals.shape)}, but got shape "
            f"{list(view_dirs.shape)}",
        )
    _check_finite_directions("normals", normals, fn)
    _check_finite_directions("view_dirs", view_dirs, fn)
    _check_kernel(kernel, lobe, fn)
    exponent = _roughness_exponent(exponent, roughness, lobe, normals, fn)
    if (view_dirs.requires_grad and torch.is_grad_enabled()) or _func.transformed():
        r = reflect(view_dirs, normals)
        n = _checked_lookup_args(faces, r, exponent, margin, boxes, "normals", fn, finite_checked=True)
        both = torch.compiler.is_compiling()
        return _glossy_lookup(faces, r, n, margin, boxes, both_faces=both, kernel=kernel, lobe=lobe)
    # the reflection is computed inside the lookup operator (same arithmetic as reflect)
    n = _checked_lookup_args(faces, normals, exponent, margin, boxes, "normals", fn, finite_checked=True)
    # one view for the whole image when view_dirs does not vary over (H, W) (shapes, not strides:
    # a vmapped tensor has none)
    vd = view_dirs.reshape((1,) * (4 - view_dirs.dim()) + tuple(view_dirs.shape))
    one_view = vd.shape[1] == 1 and vd.shape[2] == 1
    v = torch.broadcast_to(vd if one_view else view_dirs, (normals.shape[0], 1, 1, 3) if one_view else normals.shape)
    v = v.reshape(v.shape[0], -1, 3)
    return _glossy_lookup(faces, normals, n, margin, boxes, both_faces=False, view=v, kernel=kernel, lobe=lobe)
