r"""Glossy environmental reflections from dual-paraboloid maps and summed-area tables.

This module implements the application of Hensley, Scheuermann, Singh and Lastra, "Interactive
Summed-Area Table Generation for Glossy Environmental Reflections" (SIGGRAPH 2005 sketch): an
environment stored as the two faces of a dual-paraboloid map (Heidrich & Seidel 1998), a
summed-area table (SAT) built for each face at every call, and glossy reflections read from it
with one box per lookup whose size comes from the glossiness. Everything is differentiable with
respect to the environment, the glossiness and the directions (hence the normals).

Conventions (used by every function here):

* **World axes.** Right-handed, ``+y`` up. A camera with the default orientation looks along
  ``-z`` with ``+x`` to its right (the OpenGL convention used by :mod:`examples`).
* **Equirectangular (latitude-longitude) maps** are ``(N, C, H, 2H)``. Texel ``(i, j)`` has
  polar angle ``theta = pi (i + 0.5) / H`` measured from ``+y`` (row 0 is the zenith) and azimuth
  ``phi = 2 pi (j + 0.5) / W - pi``; its direction is
  ``(sin(theta) sin(phi), cos(theta), -sin(theta) cos(phi))``. So the image centre looks along
  ``-z`` (in front of the default camera), the right quarter along ``+x`` and the left/right edges
  (the longitude seam, which the warps wrap around) along ``+z``.
* **Dual-paraboloid faces** are ``(N, 2, C, S, S)``. Face 0 ("front") holds the hemisphere
  ``z >= 0``, face 1 ("back") ``z < 0``, with the same orientation,
  ``(s, t) = (x, y) / (1 + |z|)``, so that rim points (``z = 0``) have the same ``(s, t)`` on both
  faces. The inverse is ``d = (2s, 2t, ±(1 - r²)) / (1 + r²)``, ``r² = s² + t²`` and the solid
  angle ``dω = 4 / (1 + r²)² ds dt``. The map is the stereographic projection from the opposite
  pole: it is conformal and maps circles on the sphere to circles.
* **Margin and seam.** A face covers the square ``[-m, m]²`` with ``m = 1 + margin`` (default
  ``margin = DEFAULT_MARGIN``), i.e. it also stores a band of the other hemisphere beyond its unit
  disc. Lookups within ``|z| < seam_band(margin)`` of the seam are done in both faces and blended
  smoothly (:func:`seam_band`), so glossy lookups are continuous across the seam. Column ``j``
  of a face is ``s = m (2 (j + 0.5) / S - 1)`` (left to right) and row ``i`` is
  ``t = m (1 - 2 (i + 0.5) / S)`` (row 0 at the top, ``+y`` up). The same ``margin`` must be
  passed to every function that reads a given set of faces.

Glossy lookups (:func:`glossy_lookup`). A Phong lobe ``max(0, ω·R)^n`` around a reflection
direction ``R`` is replaced by a square box. Its angular half-width is the equal-variance rule
``a(n) = sqrt(3 / (n + 2))`` radians: a uniform box of half-width ``a`` has the per-axis variance
``a² / 3``, and the normalised lobe has the per-axis variance ``1 / (n + 2)`` (from ``E[cos θ] =
(n + 1) / (n + 2)`` and ``1 - cos θ ≈ θ² / 2``; for large ``n`` this is the familiar ``sqrt(3 /
n)``). It is clamped to ``MAX_HALF_ANGLE`` (exponents below ``3 / MAX_HALF_ANGLE² - 2`` give the
widest box). Against :func:`brute_force_glossy` on the shipped maps, rules ``a = sqrt(k / (n +
2))`` with ``k`` = 2.5 and 3 were the best of ``k`` in 2, 2.5, 3, 4, within about 20 % of each
other (``benchmarks/glossy_accuracy.py --rule-k``); the equal-variance 3 is kept. The cone of
half-angle ``a`` around ``R`` maps, in closed form, to the disc of centre ``(x, y) / (|z| + cos
a)`` and radius ``sin a / (|z| + cos a)`` on the face of ``R``; the box is that disc's bounding
square (for small ``a`` its half-width is ``a (1 + r²) / 2``, the conformal factor), narrowed to
``sqrt(h² - τ² / 4)`` for texels of width ``τ`` (box plus texel keep the lobe's variance), never
narrower than ``MIN_BOX_TEXELS`` texels (so mirror-like lobes read the area-weighted mean of the
texels under a half-texel box, and the SAT differences of tiny boxes do not cancel), clipped to
the face. The lookup returns the solid-angle-weighted mean over the box::

    box(SAT(L · dω)) / box(SAT(dω)),

so a constant environment gives that constant to rounding. The tables are float64 whatever the
dtype of the faces (HDR maps reach 3.6e4, and a table sums up to ``S²`` such values).

:func:`mipmap_glossy_lookup` is the approach a user would otherwise take (prefiltered mip-maps,
as in nvdiffrec's split-sum): an average-pooling pyramid of each face sampled trilinearly at the
same box centre, at the level whose texel equals the box width. :func:`brute_force_glossy` is the
float64 reference: the sum over all equirectangular texels of ``L · max(0, ω·R)^n · dω`` divided by
the sum of the weights.
"""

from __future__ import annotations

import functools
import math
import reprlib
from typing import NamedTuple

import kornia.geometry.transform as KT
import torch
import torch.nn.functional as F
from torch import Tensor, nn

import torchsat
from torchsat import _func

__all__ = [
    "DEFAULT_MARGIN",
    "MAX_HALF_ANGLE",
    "MIN_BOX_TEXELS",
    "BOX_MIXTURES",
    "direction_to_paraboloid",
    "paraboloid_to_direction",
    "face_texel_solid_angle",
    "equirect_directions",
    "equirect_solid_angle",
    "sample_equirect",
    "equirect_to_paraboloid",
    "paraboloid_to_equirect",
    "lobe_half_angle",
    "seam_band",
    "glossy_lookup",
    "mipmap_glossy_lookup",
    "brute_force_glossy",
    "PREFILTER_EXPONENTS",
    "PrefilteredGlossy",
    "prefilter_glossy",
    "prefiltered_glossy_lookup",
    "roughness_to_exponent",
    "reflect",
    "render_glossy",
    "EquirectToParaboloid",
    "GlossyRenderer",
]

DEFAULT_MARGIN: float = 0.25
"""Default band beyond the unit disc stored on each face, in face units (faces cover ``[-1.25, 1.25]²``)."""

MAX_HALF_ANGLE: float = 1.2
"""Widest box half-angle in radians (exponents below ``3 / 1.2² - 2 ≈ 0.083`` all get this box)."""

_MIN_EXPONENT: float = 3.0 / MAX_HALF_ANGLE**2 - 2.0
MIN_BOX_TEXELS: float = 0.25
"""Smallest box half-width in face texels (mirror-like lobes read the <= 4 texels under it)."""

BOX_MIXTURES: dict[int, tuple[tuple[float, ...], tuple[float, ...]]] = {
    1: ((1.0,), (1.0,)),
    2: ((0.7, 1.197), (0.4529, 0.5471)),
    3: ((0.5986, 0.9, 1.2903), (0.2658, 0.3687, 0.3655)),
}
"""Concentric-box mixtures for ``glossy_lookup(boxes=K)``: half-width factors ``s_k`` and weights ``c_k``."""

_MIN_DEN: float = 0.05  # smallest |z_f| + cos(a) used for a box (only off-band lookups get less)


# ----------------------------------------------------------------------------------------------
# validation helpers
# ----------------------------------------------------------------------------------------------
def _check_floating(name: str, x: Tensor) -> None:
    if not isinstance(x, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if not x.is_floating_point():
        raise TypeError(f"{name} must be a floating-point tensor, got dtype {x.dtype}")


def _check_directions(name: str, d: Tensor, min_ndim: int = 1) -> None:
    _check_floating(name, d)
    if d.ndim < min_ndim or d.shape[-1] != 3:
        want = "(..., 3)" if min_ndim <= 1 else "(N, ..., 3)"
        raise ValueError(f"{name} must have shape {want}, got {tuple(d.shape)}")


def _check_faces(faces: Tensor) -> None:
    _check_floating("faces", faces)
    if faces.ndim != 5 or faces.shape[1] != 2 or faces.shape[-1] != faces.shape[-2]:
        raise ValueError(f"faces must have shape (N, 2, C, S, S), got {tuple(faces.shape)}")
    if faces.shape[-1] < 1 or faces.shape[2] < 1:
        raise ValueError(f"faces must have C >= 1 and S >= 1, got {tuple(faces.shape)}")


def _check_margin(margin: float) -> float:
    margin = float(margin)
    if not math.isfinite(margin) or margin < 0:
        raise ValueError(f"margin must be a finite number >= 0, got {margin}")
    return 1.0 + margin


def _check_equirect(equirect: Tensor) -> None:
    _check_floating("equirect", equirect)
    if equirect.ndim != 4 or equirect.shape[-1] != 2 * equirect.shape[-2] or equirect.shape[-2] < 1:
        raise ValueError(f"equirect must have shape (N, C, H, 2H), got {tuple(equirect.shape)}")


def _checking_values(x: Tensor) -> bool:
    """Whether to run the data-dependent checks of ``x``: not while compiling, not on meta tensors."""
    return not torch.compiler.is_compiling() and x.device.type != "meta"


def _check_same_device(name_a: str, a: Tensor, name_b: str, b: Tensor) -> None:
    if a.device != b.device:
        raise ValueError(
            f"{name_a} and {name_b} must be on the same device, got {name_a} on {a.device} and {name_b} on {b.device}"
        )


def _check_finite_directions(name: str, d: Tensor) -> None:
    # zero-length directions are accepted (they look up a direction on the seam); NaN/Inf are not
    # one sum first: it is finite unless an entry is NaN/Inf (or the sum overflows: then look closer)
    # (under torch.func, the plain tensor: all vmapped samples at once)
    d = _func.plain(d)
    if _checking_values(d) and not bool(torch.isfinite(d.sum())) and not bool(torch.isfinite(d).all()):
        bad = int((~torch.isfinite(d)).any(-1).sum())
        raise ValueError(
            f"{name} must be finite (no NaN or Inf), got NaN or Inf in {bad} of the {d[..., 0].numel()} "
            f"directions of shape {tuple(d.shape)}"
        )


def _as_exponent(exponent: Tensor | float, dtype: torch.dtype | None = None, device=None) -> Tensor:
    """``exponent`` as a floating tensor (of ``dtype`` and on ``device`` when given), checked ``>= 0``."""
    if isinstance(exponent, Tensor):
        if exponent.is_complex():
            raise TypeError(f"exponent must be a real tensor, got dtype {exponent.dtype}")
        n = exponent
    else:
        if isinstance(exponent, (str, bytes)):
            raise TypeError(f"exponent must be a number or a tensor, got {type(exponent).__name__} {exponent!r}")
        try:
            n = torch.as_tensor(exponent, dtype=dtype, device=device)
        except (TypeError, ValueError, RuntimeError):
            raise TypeError(
                f"exponent must be a number or a tensor, got {type(exponent).__name__} {reprlib.repr(exponent)}"
            ) from None
        if n.is_complex():
            raise TypeError(f"exponent must be a real number, got {exponent!r}")
    if dtype is None:
        dtype = n.dtype if n.is_floating_point() else torch.get_default_dtype()
    n = n.to(device=device if device is not None else n.device, dtype=dtype)
    if _checking_values(n):
        bad = ~(_func.plain(n) >= 0)
        if bool(bad.any()):
            raise ValueError(
                f"exponent must be >= 0 and not NaN everywhere, got {_func.plain(n)[bad].flatten()[0].item()}"
            )
    return n


def _exponent_tensor(exponent: Tensor | float, batch_shape: torch.Size, like: Tensor) -> Tensor:
    n = _as_exponent(exponent, like.dtype, like.device)
    try:
        return torch.broadcast_to(n, batch_shape)
    except RuntimeError:
        raise ValueError(
            f"exponent must be broadcastable to the direction shape {tuple(batch_shape)}, got {tuple(n.shape)}"
        ) from None


def _checked_lookup_args(
    faces: Tensor,
    directions: Tensor,
    exponent: Tensor | float,
    margin: float,
    boxes: int,
    name: str,
    finite_checked: bool = False,
) -> Tensor:
    """The checks of :func:`glossy_lookup`'s arguments; returns the exponents broadcast to the lookups."""
    _check_faces(faces)
    _check_margin(margin)
    _check_directions(name, directions, min_ndim=2)
    _check_same_device("faces", faces, name, directions)
    _split_batch(faces.shape[0], directions)
    if boxes not in BOX_MIXTURES:
        raise ValueError(f"boxes must be one of {sorted(BOX_MIXTURES)}, got {boxes!r}")
    if not finite_checked:
        _check_finite_directions(name, directions)
    return _exponent_tensor(exponent, directions.shape[:-1], directions)


def _split_batch(faces_n: int, directions: Tensor) -> None:
    if directions.ndim < 2 or directions.shape[0] != faces_n:
        raise ValueError(
            f"directions must have shape (N, ..., 3) with N = {faces_n} (the batch of the environment), "
            f"got {tuple(directions.shape)}"
        )


# ----------------------------------------------------------------------------------------------
# mapping
# ----------------------------------------------------------------------------------------------
def direction_to_paraboloid(directions: Tensor) -> tuple[Tensor, Tensor]:
    r"""Map directions to dual-paraboloid face coordinates.

    ``(s, t) = (x, y) / (1 + |z|)`` on face 0 for ``z >= 0`` and face 1 for ``z < 0``. The
    directions need not be unit length (they are normalised first).

    Args:
        directions: directions, any leading shape.

    Returns:
        ``(uv, face)``: ``uv`` the face coordinates ``(s, t)`` with ``s² + t² <= 1``, same dtype as
        ``directions``; ``face`` the face index (int64, 0 front, 1 back).

    Shape:
        - directions: :math:`(..., 3)`
        - uv: :math:`(..., 2)`, face: :math:`(...)`

    Example:
        >>> uv, face = direction_to_paraboloid(torch.tensor([[0.0, 0.0, 1.0], [1.0, 0.0, -1.0]]))
        >>> uv
        tensor([[0.0000, 0.0000],
                [0.4142, 0.0000]])
        >>> face
        tensor([0, 1])
    """
    _check_directions("directions", directions)
    d = F.normalize(directions, dim=-1, eps=1e-30)
    x, y, z = d.unbind(-1)
    face = (z < 0).long()
    den = 1 + z.abs()
    return torch.stack([x / den, y / den], dim=-1), face


def paraboloid_to_direction(uv: Tensor, face: Tensor | int) -> Tensor:
    r"""Map dual-paraboloid face coordinates back to unit directions.

    ``d = (2s, 2t, ±(1 - r²)) / (1 + r²)`` with ``+`` on face 0 and ``-`` on face 1. Points with
    ``r > 1`` (the margin) map into the other hemisphere.

    Args:
        uv: face coordinates ``(s, t)``.
        face: face index per point (0 or 1), broadcastable to ``uv.shape[:-1]``.

    Returns:
        Unit directions, same dtype as ``uv``.

    Shape:
        - uv: :math:`(..., 2)`, face: broadcastable to :math:`(...)`
        - output: :math:`(..., 3)`

    Example:
        >>> paraboloid_to_direction(torch.tensor([[0.0, 0.0], [1.0, 0.0]]), torch.tensor([1, 0]))
        tensor([[ 0.,  0., -1.],
                [ 1.,  0.,  0.]])
    """
    _check_floating("uv", uv)
    if uv.ndim < 1 or uv.shape[-1] != 2:
        raise ValueError(f"uv must have shape (..., 2), got {tuple(uv.shape)}")
    face = torch.as_tensor(face, device=uv.device)
    if bool(((face != 0) & (face != 1)).any()):
        raise ValueError("face must be 0 (front, z >= 0) or 1 (back, z < 0)")
    s, t = uv.unbind(-1)
    r2 = s * s + t * t
    sign = 1 - 2 * face.to(uv.dtype)
    z = sign * (1 - r2)
    return torch.stack([2 * s, 2 * t, z], dim=-1) / (1 + r2).unsqueeze(-1)


def _corner_solid_angle(s: Tensor, t: Tensor) -> Tensor:
    # G(s, t) = ∫_0^s ∫_0^t 4 / (1 + x² + y²)² dy dx, in closed form.
    a = torch.sqrt(1 + s * s)
    b = torch.sqrt(1 + t * t)
    return 2 * (s / a * torch.atan(t / a) + t / b * torch.atan(s / b))


@functools.lru_cache(maxsize=16)
def _texel_solid_angle_cached(size: int, extent: float) -> Tensor:
    edges = torch.linspace(-extent, extent, size + 1, dtype=torch.float64)
    s = edges.view(1, -1)
    t = edges.flip(0).view(-1, 1)  # row 0 at the top (t = +m)
    g = _corner_solid_angle(s, t)
    # texel (i, j) spans s in [e_j, e_j+1], t in [t_{i+1}, t_i]
    return (g[:-1, 1:] - g[:-1, :-1] - g[1:, 1:] + g[1:, :-1]).contiguous()


def face_texel_solid_angle(
    size: int, *, margin: float = DEFAULT_MARGIN, dtype: torch.dtype = torch.float64, device=None
) -> Tensor:
    r"""Exact solid angle of every texel of a dual-paraboloid face.

    The integral of ``4 / (1 + s² + t²)²`` over each texel, from the closed-form corner function
    ``G(s, t) = 2 [s / √(1+s²) atan(t / √(1+s²)) + t / √(1+t²) atan(s / √(1+t²))]``.

    Args:
        size: face resolution ``S``.
        margin: band beyond the unit disc (the face covers ``[-(1+margin), 1+margin]²``).
        dtype: output dtype (computed in float64).
        device: output device.

    Returns:
        Texel solid angles in steradians.

    Shape:
        - output: :math:`(S, S)`

    Example:
        >>> w = face_texel_solid_angle(64, margin=0.0)
        >>> round(float(w.sum()), 6)  # the square [-1, 1]², a bit more than the disc's 2π
        6.963358
    """
    if int(size) != size or size < 1:
        raise ValueError(f"size must be a positive integer, got {size}")
    extent = _check_margin(margin)
    return _texel_solid_angle_cached(int(size), extent).to(dtype=dtype, device=device)


def _face_texel_centres(size: int, extent: float, dtype: torch.dtype, device, supersample: int = 1) -> Tensor:
    n = size * supersample
    c = (torch.arange(n, dtype=dtype, device=device) + 0.5) * (2 * extent / n) - extent
    s = c.view(1, -1).expand(n, n)
    t = c.flip(0).view(-1, 1).expand(n, n)
    return torch.stack([s, t], dim=-1)


def equirect_directions(
    height: int, width: int | None = None, *, dtype: torch.dtype = torch.float32, device=None
) -> Tensor:
    r"""Unit direction of every texel centre of an equirectangular map.

    ``theta = pi (i + 0.5) / H`` from ``+y``, ``phi = 2 pi (j + 0.5) / W - pi``,
    ``d = (sin(theta) sin(phi), cos(theta), -sin(theta) cos(phi))``.

    Args:
        height: number of rows ``H``.
        width: number of columns ``W`` (default ``2 H``).
        dtype: output dtype.
        device: output device.

    Returns:
        Unit directions.

    Shape:
        - output: :math:`(H, W, 3)`

    Example:
        >>> d = equirect_directions(2, 4)
        >>> d.shape
        torch.Size([2, 4, 3])
        >>> torch.allclose(d.norm(dim=-1), torch.ones(2, 4))
        True
    """
    width = 2 * height if width is None else width
    if int(height) != height or height < 1 or int(width) != width or width < 1:
        raise ValueError(f"height and width must be positive integers, got {height} and {width}")
    theta = (torch.arange(height, dtype=torch.float64, device=device) + 0.5) * (math.pi / height)
    phi = (torch.arange(width, dtype=torch.float64, device=device) + 0.5) * (2 * math.pi / width) - math.pi
    st, ct = theta.sin().view(-1, 1), theta.cos().view(-1, 1)
    sp, cp = phi.sin().view(1, -1), phi.cos().view(1, -1)
    d = torch.stack([st * sp, ct.expand(-1, width), -st * cp], dim=-1)
    return d.to(dtype)


def equirect_solid_angle(
    height: int, width: int | None = None, *, dtype: torch.dtype = torch.float64, device=None
) -> Tensor:
    r"""Exact solid angle of every texel of an equirectangular map.

    ``dω_ij = (2 pi / W) (cos(theta_i) - cos(theta_{i+1}))`` for the texel between polar angles
    ``theta_i = pi i / H`` and ``theta_{i+1}``. The texels sum to ``4 pi``.

    Args:
        height: number of rows ``H``.
        width: number of columns ``W`` (default ``2 H``).
        dtype: output dtype (computed in float64).
        device: output device.

    Returns:
        Texel solid angles in steradians.

    Shape:
        - output: :math:`(H, W)`

    Example:
        >>> w = equirect_solid_angle(8)
        >>> round(float(w.sum() / math.pi), 12)
        4.0
    """
    width = 2 * height if width is None else width
    if int(height) != height or height < 1 or int(width) != width or width < 1:
        raise ValueError(f"height and width must be positive integers, got {height} and {width}")
    edges = torch.arange(height + 1, dtype=torch.float64, device=device) * (math.pi / height)
    band = (edges[:-1].cos() - edges[1:].cos()) * (2 * math.pi / width)
    return band.view(-1, 1).expand(height, width).to(dtype)


def _direction_to_equirect_grid(d: Tensor, width: int) -> Tensor:
    # normalised grid_sample coordinates into an equirect padded by one wrapped column per side
    x, y, z = d.unbind(-1)
    phi = torch.atan2(x, -z)  # [-pi, pi]
    theta = torch.acos(y.clamp(-1, 1))
    u_px = (phi + math.pi) * (width / (2 * math.pi)) + 1.0  # +1: the wrapped column on the left
    gx = u_px * (2.0 / (width + 2)) - 1
    gy = theta * (2 / math.pi) - 1
    return torch.stack([gx, gy], dim=-1)


def _wrap_pad(equirect: Tensor) -> Tensor:
    return torch.cat([equirect[..., -1:], equirect, equirect[..., :1]], dim=-1)


def _sample_equirect(equirect: Tensor, grid: Tensor) -> Tensor:
    """Bilinear lookup with longitude wrap; grid (N, Ho, Wo, 2) from _direction_to_equirect_grid."""
    padded = _wrap_pad(equirect)
    return KT.remap(
        padded,
        grid[..., 0],
        grid[..., 1],
        mode="bilinear",
        padding_mode="border",
        align_corners=False,
        normalized_coordinates=True,
    )


def sample_equirect(equirect: Tensor, directions: Tensor) -> Tensor:
    r"""Bilinear lookup of an equirectangular map along directions (no filtering), e.g. for backgrounds.

    Uses kornia ``remap`` with the longitude wrapped and the poles clamped. Differentiable with
    respect to ``equirect`` and ``directions``.

    Args:
        equirect: equirectangular environment.
        directions: lookup directions, need not be unit length.

    Returns:
        Radiance, dtype of ``equirect``.

    Shape:
        - equirect: :math:`(N, C, H, 2H)`
        - directions: :math:`(N, *, 3)`
        - output: :math:`(N, C, *)`

    Example:
        >>> env = torch.arange(8.0).view(1, 1, 2, 4)
        >>> sample_equirect(env, torch.tensor([[[0.0, 1.0, 0.0], [0.0, -1.0, 0.0]]]))
        tensor([[[1.5000, 5.5000]]])
    """
    _check_equirect(equirect)
    _check_directions("directions", directions, min_ndim=2)
    _check_same_device("equirect", equirect, "directions", directions)
    _split_batch(equirect.shape[0], directions)
    n_batch, c = equirect.shape[:2]
    d = F.normalize(directions, dim=-1, eps=1e-30).reshape(n_batch, 1, -1, 3)
    grid = _direction_to_equirect_grid(d, equirect.shape[-1]).to(equirect.dtype)
    out = _sample_equirect(equirect, grid)
    return out.reshape(n_batch, c, *directions.shape[1:-1])


def equirect_to_paraboloid(
    equirect: Tensor, size: int, *, margin: float = DEFAULT_MARGIN, supersample: int = 2
) -> Tensor:
    r"""Warp an equirectangular environment to the two faces of a dual-paraboloid map.

    Every face texel is the solid-angle-weighted mean of ``supersample²`` bilinear samples of the
    equirectangular map (kornia ``remap``, longitude wrapped, poles clamped) at the directions of
    sub-texel centres. Differentiable with respect to ``equirect``.

    Args:
        equirect: equirectangular environment (see the module conventions).
        size: face resolution ``S``.
        margin: band beyond the unit disc stored on each face.
        supersample: sub-samples per texel and axis (``>= 1``).

    Returns:
        The faces, same dtype as ``equirect``.

    Shape:
        - equirect: :math:`(N, C, H, 2H)`
        - output: :math:`(N, 2, C, S, S)`

    Example:
        >>> env = torch.rand(1, 3, 16, 32)
        >>> equirect_to_paraboloid(env, 8).shape
        torch.Size([1, 2, 3, 8, 8])
    """
    _check_equirect(equirect)
    extent = _check_margin(margin)
    if int(size) != size or size < 1:
        raise ValueError(f"size must be a positive integer, got {size}")
    if int(supersample) != supersample or supersample < 1:
        raise ValueError(f"supersample must be a positive integer, got {supersample}")
    size, k = int(size), int(supersample)
    n_batch, c, _, width = equirect.shape
    dtype, device = equirect.dtype, equirect.device
    uv = _face_texel_centres(size, extent, torch.float64, device, supersample=k)  # (Sk, Sk, 2)
    weight = 4 / (1 + (uv * uv).sum(-1)) ** 2  # dω density at the sub-samples
    faces = []
    for face in (0, 1):
        d = paraboloid_to_direction(uv, face)
        grid = _direction_to_equirect_grid(d, width).to(dtype).unsqueeze(0).expand(n_batch, -1, -1, -1)
        samples = _sample_equirect(equirect, grid)  # (N, C, Sk, Sk)
        if k > 1:
            w = weight.to(dtype)
            num = F.avg_pool2d(samples * w, k)
            den = F.avg_pool2d(w.view(1, 1, *w.shape), k)
            samples = num / den
        faces.append(samples)
    return torch.stack(faces, dim=1)


def paraboloid_to_equirect(faces: Tensor, height: int, *, margin: float = DEFAULT_MARGIN) -> Tensor:
    r"""Warp dual-paraboloid faces back to an equirectangular map (to look at them).

    Each equirectangular texel centre is looked up bilinearly in the face of its hemisphere.

    Args:
        faces: dual-paraboloid faces.
        height: output height ``H`` (the width is ``2 H``).
        margin: the margin the faces were made with.

    Returns:
        The equirectangular map, same dtype as ``faces``.

    Shape:
        - faces: :math:`(N, 2, C, S, S)`
        - output: :math:`(N, C, H, 2H)`

    Example:
        >>> faces = torch.ones(1, 2, 3, 8, 8)
        >>> paraboloid_to_equirect(faces, 4).shape
        torch.Size([1, 3, 4, 8])
    """
    _check_faces(faces)
    extent = _check_margin(margin)
    if int(height) != height or height < 1:
        raise ValueError(f"height must be a positive integer, got {height}")
    n_batch, _, c, size, _ = faces.shape
    d = equirect_directions(int(height), dtype=torch.float64, device=faces.device)
    uv, face = direction_to_paraboloid(d)
    grid = torch.stack([uv[..., 0] / extent, -uv[..., 1] / extent], dim=-1).to(faces.dtype)
    grid = grid.unsqueeze(0).expand(n_batch, -1, -1, -1)
    out = [
        KT.remap(
            faces[:, f],
            grid[..., 0],
            grid[..., 1],
            mode="bilinear",
            padding_mode="border",
            align_corners=False,
            normalized_coordinates=True,
        )
        for f in (0, 1)
    ]
    return torch.where(face.bool(), out[1], out[0])


# ----------------------------------------------------------------------------------------------
# glossy lookups
# ----------------------------------------------------------------------------------------------
def lobe_half_angle(exponent: Tensor | float) -> Tensor:
    r"""Angular half-width of the box that stands for a Phong lobe of exponent ``n``.

    The equal-variance rule ``a = sqrt(3 / (n + 2))`` radians (see the module docstring), clamped
    to ``MAX_HALF_ANGLE`` (that is, ``n`` is clamped below at ``3 / MAX_HALF_ANGLE² - 2``; the
    gradient is zero there).

    Args:
        exponent: Phong exponents ``n >= 0`` (a number or a tensor).

    Returns:
        Half-angles in radians, same shape (the float dtype of ``exponent`` or the default dtype).

    Raises:
        TypeError: if ``exponent`` is not a real number or tensor.
        ValueError: if an exponent is negative or NaN.

    Example:
        >>> lobe_half_angle(torch.tensor([1.0, 298.0, 0.0]))
        tensor([1.0000, 0.1000, 1.2000])
    """
    return _half_angle(_as_exponent(exponent))


def _half_angle(n: Tensor) -> Tensor:
    return torch.sqrt(3.0 / (n.clamp(min=_MIN_EXPONENT) + 2.0))


def _face_box(xy: Tensor, zf: Tensor, ca: Tensor, sa: Tensor, extent: float, texel: float = 0.0, h_min: float = 0.0):
    """Bounding square of the cone (axis (x, y, zf) in face coordinates, half-angle a) on a face.

    Returns the centre ``(s, t)`` and the half-widths ``(hs, ht)`` (each ``(..., 2)``) after
    clipping to the face, in face units. The half-width ``h`` of the cone's square is reduced to
    ``sqrt(h² - texel² / 4)`` (at least ``h_min``) so that the box plus the texel it filters have
    the lobe's variance. ``zf + ca`` is clamped below at ``_MIN_DEN`` (only lookups outside the
    face's seam band, which get weight 0, come near it).
    """
    den = (zf + ca).clamp(min=_MIN_DEN)
    centre = xy / den.unsqueeze(-1)
    h = sa / den
    h = (h * h - 0.25 * texel * texel).clamp(min=h_min * h_min).sqrt().unsqueeze(-1)
    lo = (centre - h).clamp(min=-extent)
    hi = (centre + h).clamp(max=extent)
    # a box entirely off the face gets zero width (and so zero area)
    return (lo + hi) * 0.5, ((hi - lo) * 0.5).clamp(min=0.0)


def _lobe_boxes(directions: Tensor, exponent: Tensor, extent: float):
    """Own face, box centre (s, t) and half-widths (hs, ht) in face units, clipped to the face."""
    d = F.normalize(directions, dim=-1, eps=1e-30)
    face = (d[..., 2] < 0).to(d.dtype)
    a = _half_angle(exponent)
    centre, half = _face_box(d[..., :2], d[..., 2].abs(), torch.cos(a), torch.sin(a), extent)
    return face, centre[..., 0], centre[..., 1], half[..., 0], half[..., 1]


def seam_band(margin: float = DEFAULT_MARGIN) -> float:
    r"""Half-width ``β`` (in ``z``) of the band around the seam where two lookups are blended.

    A direction with ``|z| < β`` is looked up in both faces (its image lies inside both, thanks
    to the margin) and the two results are mixed with the weight
    ``w_front = smoothstep((z + β) / (2 β))`` (``w_back = 1 - w_front``), so lookups are
    continuous across the seam. ``β = (m² - 1) / (m² + 1)`` with ``m = 1 + margin`` is the widest
    band whose directions still map inside the other face (``z_f = -β`` is the circle ``r = m``).

    Args:
        margin: the face margin.

    Returns:
        ``β`` (0 for ``margin = 0``: a hard switch at the rim).

    Example:
        >>> round(seam_band(0.25), 4)
        0.2195
    """
    m = _check_margin(margin)
    return (m * m - 1) / (m * m + 1)


def _front_weight(z: Tensor, beta: float) -> Tensor:
    if beta <= 0:
        return (z >= 0).to(z.dtype)
    u = ((z + beta) * (0.5 / beta)).clamp(0.0, 1.0)
    return u * u * (3 - 2 * u)


def _solid_angle(size: int, extent: float) -> Tensor:
    """Texel solid angles (S, S), float64 on the CPU (cached, except while compiling)."""
    # torch.compile traces the uncached function (it warns about, and ignores, the lru_cache)
    if torch.compiler.is_compiling():
        return _texel_solid_angle_cached.__wrapped__(size, extent)
    return _texel_solid_angle_cached(size, extent)


def _build_table(faces: Tensor, extent: float) -> Tensor:
    """SAT of [L·dω, dω] with the two faces side by side: (N, C+1, S+1, 2S+1), float64."""
    n_batch, _, c, size, _ = faces.shape
    w = _solid_angle(size, extent).to(faces.device)
    f64 = faces.to(torch.float64)
    weighted = torch.cat([f64 * w, w.expand(n_batch, 2, 1, size, size)], dim=2)  # (N, 2, C+1, S, S)
    side_by_side = weighted.permute(0, 2, 3, 1, 4).reshape(n_batch, c + 1, size, 2 * size)
    return torchsat.sat(side_by_side)


def glossy_lookup(
    faces: Tensor,
    directions: Tensor,
    exponent: Tensor | float,
    *,
    margin: float = DEFAULT_MARGIN,
    boxes: int = 1,
) -> Tensor:
    r"""Glossy (Phong-lobe filtered) radiance from a dual-paraboloid environment via SATs.

    Builds the float64 SATs of ``L · dω`` and ``dω`` of both faces (on every call: the environment
    may change every frame) and returns, for each direction ``R`` with exponent ``n``,

    .. math:: \frac{\mathrm{box}(\mathrm{SAT}(L\,d\omega))}{\mathrm{box}(\mathrm{SAT}(d\omega))}

    over the box of the module docstring (equal-variance half-angle ``sqrt(3 / (n + 2))``, the
    bounding square of the cone's image on the face of ``R``, clipped to the face). Within the
    seam band ``|z| < seam_band(margin)`` the lookup is done in both faces and blended (see
    :func:`seam_band`), so the result is continuous across the seam. Differentiable with respect
    to ``faces``, ``directions`` and ``exponent``.

    ``boxes > 1`` replaces the single box (the paper's lookup) by a mixture of concentric boxes,
    ``sum_k c_k box(s_k a)``, whose half-widths ``s_k`` and weights ``c_k`` (:data:`BOX_MIXTURES`)
    were fitted to a Gaussian of the same variance (least squares; the L1 distance of the kernel
    to that Gaussian falls from 0.58 for one box to 0.39 for two and 0.31 for three). It costs
    ``boxes`` lookups per direction and is closer to brute force on the shipped maps
    (``benchmarks/glossy_accuracy.py --boxes 1 2 3``).

    The SAT rebuild and all the lookups run in one operator (``torch.ops.torchsat._glossy_lookup``,
    with a registered backward ``_glossy_lookup_backward``; its double backward is not
    supported). On the CPU it is one fused pass per direction, no intermediate tensors,
    deterministic gradients for a given thread count; on CUDA, MPS and XPU the same arithmetic
    runs as ATen ops in chunks of directions (``docs/devices.md``).

    It can be compiled with ``torch.compile(fullgraph=True)``; while compiling, the checks of the
    values (finite directions, exponents ``>= 0``) are skipped.

    Args:
        faces: dual-paraboloid environment (module conventions).
        directions: lookup (reflection) directions, need not be unit length.
        exponent: Phong exponents ``n >= 0``, broadcastable to ``directions.shape[:-1]``.
        margin: the margin the faces were made with.
        boxes: boxes per lookup, 1 (default), 2 or 3.

    Returns:
        Filtered radiance, dtype of ``faces``.

    Shape:
        - faces: :math:`(N, 2, C, S, S)`
        - directions: :math:`(N, *, 3)`
        - exponent: broadcastable to :math:`(N, *)`
        - output: :math:`(N, C, *)`

    Example:
        >>> faces = torch.full((1, 2, 3, 16, 16), 2.5)
        >>> d = torch.randn(1, 5, 3)
        >>> out = glossy_lookup(faces, d, torch.tensor([[1.0, 10.0, 100.0, 1e3, 1e4]]))
        >>> out.shape, torch.allclose(out, torch.full_like(out, 2.5))
        (torch.Size([1, 3, 5]), True)
        >>> torch.allclose(glossy_lookup(faces, d, 50.0, boxes=3), torch.full((1, 3, 5), 2.5))
        True
    """
    n = _checked_lookup_args(faces, directions, exponent, margin, boxes, "directions")
    # torch.compile cannot trace the data-dependent gather of the seam band: look up every
    # direction in both faces there (the same values, about twice the box lookups)
    return _glossy_lookup(faces, directions, n, margin, boxes, both_faces=torch.compiler.is_compiling())


def _glossy_lookup(
    faces: Tensor,
    directions: Tensor,
    n: Tensor,
    margin: float,
    boxes: int,
    both_faces: bool,
    view: Tensor | None = None,
) -> Tensor:
    """:func:`glossy_lookup` on checked inputs (``n`` broadcast to ``directions.shape[:-1]``).

    One operator (``torch.ops.torchsat._glossy_lookup``) does the SAT rebuild and every lookup, on
    every device (:func:`_glossy_lookup_composite`, the same arithmetic as tensor ops, is the tests'
    reference; ``both_faces`` only matters there). With a ``view`` (``(N, 1, 3)`` or ``(N, P, 3)``,
    no gradient), ``directions`` are normals and the lookups are along ``reflect(view, directions)``,
    computed inside the operator.
    """
    extent = 1.0 + float(margin)
    n_batch, _, c, size, _ = faces.shape
    batch_shape = directions.shape[:-1]
    dtype = directions.dtype if directions.dtype in (torch.float32, torch.float64) else torch.float32
    widths, weights = BOX_MIXTURES[boxes]
    out, _table = torch.ops.torchsat._glossy_lookup(
        faces if faces.dtype in (torch.float32, torch.float64) else faces.float(),
        _solid_angle(size, extent).to(faces.device),
        directions.reshape(n_batch, -1, 3).to(dtype),
        n.reshape(n_batch, -1).to(dtype),
        extent,
        seam_band(margin),
        MIN_BOX_TEXELS,
        MAX_HALF_ANGLE,
        _MIN_DEN,
        list(widths),
        list(weights),
        None if view is None else view.to(dtype),
    )
    return out.reshape(n_batch, c, *batch_shape[1:]).to(faces.dtype)


def _glossy_lookup_composite(
    faces: Tensor, directions: Tensor, n: Tensor, margin: float, boxes: int, both_faces: bool
) -> Tensor:
    """:func:`glossy_lookup` as tensor ops, on checked inputs (``n`` broadcast to ``directions.shape[:-1]``).

    The lookups in the other face, needed within the seam band only, are done for the directions
    in the band (gathered, eager) or, with ``both_faces``, for all directions with weight 0
    outside the band (no data-dependent shapes, for ``torch.compile(fullgraph=True)``).
    """
    extent = 1.0 + float(margin)
    n_batch, _, c, size, _ = faces.shape
    batch_shape = directions.shape[:-1]
    table = _build_table(faces, extent)
    d = F.normalize(directions, dim=-1, eps=1e-30).reshape(n_batch, -1, 3)
    p = d.shape[1]
    xy, z = d[..., :2], d[..., 2]
    az = z.abs()
    beta = seam_band(margin)
    texel = 2 * extent / size
    h_min = MIN_BOX_TEXELS * texel
    a = _half_angle(n.reshape(n_batch, -1))
    # face units -> normalised coordinates of the side-by-side table (width 2S, height S)
    scale = torch.tensor([0.5 / extent, -1.0 / extent], dtype=d.dtype, device=d.device)
    half_scale = scale.abs()

    def to_table(centre: Tensor, half: Tensor, face: Tensor) -> tuple[Tensor, Tensor]:
        grid = centre * scale
        grid[..., 0] += face - 0.5  # face 0 spans x in [-1, 0], face 1 [0, 1]
        return grid, half * half_scale

    own_face = (z < 0).to(d.dtype)
    w_own = _front_weight(az, beta)  # 1 outside the seam band, down to 0.5 on the seam
    other = beta > 0  # lookups within the seam band are also done in the other face
    idx = None
    if other and both_faces:

        def pick(v: Tensor) -> Tensor:
            return v

        w_other = 1 - w_own  # exactly 0 outside the band
    elif other:
        # gather the band's lookups (padded to the largest count over the batch)
        band = az < beta
        idx_list = [torch.nonzero(band[i]).squeeze(1) for i in range(n_batch)]
        count = max((len(i) for i in idx_list), default=0)
        idx = torch.zeros(n_batch, count, dtype=torch.int64, device=d.device)
        valid = torch.zeros(n_batch, count, dtype=torch.bool, device=d.device)
        for i, ii in enumerate(idx_list):
            idx[i, : len(ii)] = ii
            valid[i, : len(ii)] = True

        def pick(v: Tensor) -> Tensor:
            return torch.gather(v, 1, idx) if v.ndim == 2 else torch.gather(v, 1, idx.unsqueeze(-1).expand(-1, -1, 2))

        w_other = torch.where(valid, 1 - pick(w_own), 0.0)
        other = count > 0
    if other:
        band_xy, band_z, band_face = pick(xy), -pick(az), 1 - pick(own_face)
    grids, halves = [], []
    widths, weights = BOX_MIXTURES[boxes]
    for width in widths:
        ak = a if width == 1.0 else (a * width).clamp(max=MAX_HALF_ANGLE)
        ca, sa = torch.cos(ak), torch.sin(ak)
        g, h = to_table(*_face_box(xy, az, ca, sa, extent, texel, h_min), own_face)
        grids.append(g)
        halves.append(h)
        if other:
            g, h = to_table(*_face_box(band_xy, band_z, pick(ca), pick(sa), extent, texel, h_min), band_face)
            grids.append(g)
            halves.append(h)
    grid, half = torch.cat(grids, 1).unsqueeze(1), torch.cat(halves, 1).unsqueeze(1)
    # one call for all boxes (the op reads the coordinates in float64 whatever their dtype)
    out = torchsat.box_sample(table, grid, half, border="zeros")[:, :, 0].reshape(n_batch, c + 1, len(widths), -1)
    mean = 0
    for k, wk in enumerate(weights):
        mean = mean + out[:, :c, k, :p] * (wk / out[:, c, k, :p]).unsqueeze(1)
    res = mean * w_own.to(torch.float64).unsqueeze(1)
    if other:
        # a padded or weight-0 entry may be off its face (zero box): give it a harmless denominator
        extra = 0
        for k, wk in enumerate(weights):
            den = torch.where(w_other > 0, out[:, c, k, p:], 1.0)
            extra = extra + out[:, :c, k, p:] * (wk / den).unsqueeze(1)
        extra = extra * w_other.to(torch.float64).unsqueeze(1)
        res = res + extra if idx is None else res.scatter_add(2, idx.unsqueeze(1).expand(-1, c, -1), extra)
    return res.reshape(n_batch, c, *batch_shape[1:]).to(faces.dtype)


def _mip_pyramid(x: Tensor) -> list[Tensor]:
    levels = [x]
    while levels[-1].shape[-1] > 1:
        levels.append(F.avg_pool2d(levels[-1], 2))
    return levels


def mipmap_glossy_lookup(
    faces: Tensor, directions: Tensor, exponent: Tensor | float, *, margin: float = DEFAULT_MARGIN
) -> Tensor:
    r"""Baseline glossy lookup from an average-pooling mip-map pyramid of each face.

    What a user would otherwise write (prefiltered mip-maps sampled trilinearly, as in the
    split-sum approach of nvdiffrec): each face is average-pooled 2×2 down to 1×1, and each
    lookup samples bilinearly, in the face of its direction, at the same box centre as
    :func:`glossy_lookup`, at the fractional level ``log2(w)`` where ``w`` is the box width in
    level-0 texels (clamped to the pyramid), blending the two nearest levels linearly. Texels are
    averaged without solid-angle weights (plain pooling). Differentiable.

    Args:
        faces: dual-paraboloid environment with a power-of-two size ``S``.
        directions: lookup directions.
        exponent: Phong exponents, broadcastable to ``directions.shape[:-1]``.
        margin: the margin the faces were made with.

    Returns:
        Filtered radiance, dtype of ``faces``.

    Shape:
        - faces: :math:`(N, 2, C, S, S)`
        - directions: :math:`(N, *, 3)`
        - output: :math:`(N, C, *)`

    Example:
        >>> faces = torch.full((1, 2, 3, 16, 16), 2.5)
        >>> out = mipmap_glossy_lookup(faces, torch.randn(1, 4, 3), 50.0)
        >>> torch.allclose(out, torch.full_like(out, 2.5))
        True
    """
    _check_faces(faces)
    extent = _check_margin(margin)
    _check_directions("directions", directions, min_ndim=2)
    _check_same_device("faces", faces, "directions", directions)
    _split_batch(faces.shape[0], directions)
    n_batch, _, c, size, _ = faces.shape
    if size & (size - 1):
        raise ValueError(f"mipmap_glossy_lookup needs a power-of-two face size, got {size}")
    _check_finite_directions("directions", directions)
    batch_shape = directions.shape[:-1]
    n = _exponent_tensor(exponent, batch_shape, directions)
    face, cs, ct, hs, ht = _lobe_boxes(directions, n, extent)
    face, cs, ct, hs, ht = (v.reshape(n_batch, -1) for v in (face, cs, ct, hs, ht))
    levels = _mip_pyramid(faces.reshape(n_batch * 2, c, size, size))
    n_levels = len(levels)
    flat = torch.cat([lv.reshape(n_batch, 2, c, -1) for lv in levels], dim=-1)  # (N, 2, C, T)
    flat = flat.permute(0, 2, 1, 3).reshape(n_batch, c, -1)  # face-major per channel
    offsets, total = [], 0
    for lv in levels:
        offsets.append(total)
        total += lv.shape[-1] * lv.shape[-2]
    width_px = (hs + ht) * (size / (2 * extent))  # mean box width in level-0 texels
    lam = torch.log2(width_px.clamp(min=1.0)).clamp(max=n_levels - 1)
    l0 = lam.detach().floor().clamp(max=n_levels - 1)
    frac = lam - l0
    l0 = l0.long()
    u = (cs / extent + 1) * 0.5  # [0, 1] across the face
    v = (1 - ct / extent) * 0.5
    face_l = face.long()

    def sample(level: Tensor) -> Tensor:
        lsize = torch.div(size, torch.pow(2, level), rounding_mode="floor")
        off = torch.tensor(offsets, device=faces.device)[level]
        px = u * lsize - 0.5
        py = v * lsize - 0.5
        x0 = px.detach().floor()
        y0 = py.detach().floor()
        fx, fy = px - x0, py - y0
        x0, y0 = x0.long(), y0.long()
        acc = 0
        for dy, wy in ((0, 1 - fy), (1, fy)):
            yi = torch.minimum((y0 + dy).clamp(min=0), lsize - 1)
            for dx, wx in ((0, 1 - fx), (1, fx)):
                xi = torch.minimum((x0 + dx).clamp(min=0), lsize - 1)
                idx = face_l * total + off + yi * lsize + xi
                vals = flat.gather(2, idx.unsqueeze(1).expand(n_batch, c, -1))
                acc = acc + vals * (wx * wy).unsqueeze(1)
        return acc

    l1 = (l0 + 1).clamp(max=n_levels - 1)
    out = sample(l0) * (1 - frac).unsqueeze(1) + sample(l1) * frac.unsqueeze(1)
    return out.reshape(n_batch, c, *batch_shape[1:]).to(faces.dtype)


def brute_force_glossy(
    equirect: Tensor,
    directions: Tensor,
    exponent: Tensor | float,
    *,
    supersample: int = 1,
    chunk_elements: int = 1 << 22,
) -> Tensor:
    r"""Reference glossy lookup: the Phong lobe integrated over every equirectangular texel.

    .. math:: \frac{\sum_j L_j\, \max(0, \omega_j \cdot R)^n\, d\omega_j}
                   {\sum_j \max(0, \omega_j \cdot R)^n\, d\omega_j}

    in float64, with ``ω_j`` the texel centres and ``dω_j`` the exact texel solid angles
    (:func:`equirect_solid_angle`); with ``supersample = k`` each texel is split into ``k × k``
    sub-texels carrying its radiance (for sharp lobes). The lookups are processed in chunks of
    about ``chunk_elements`` lobe weights, so memory stays bounded; the cost is
    ``O(lookups × H × W × k²)``.

    Args:
        equirect: equirectangular environment.
        directions: lookup directions.
        exponent: Phong exponents, broadcastable to ``directions.shape[:-1]``.
        supersample: sub-texels per texel and axis.
        chunk_elements: lobe weights held at once (memory ≈ 8 bytes × 3 × this).

    Returns:
        Filtered radiance, dtype of ``equirect``.

    Shape:
        - equirect: :math:`(N, C, H, 2H)`
        - directions: :math:`(N, *, 3)`
        - output: :math:`(N, C, *)`

    Example:
        >>> env = torch.full((1, 3, 8, 16), 0.5)
        >>> brute_force_glossy(env, torch.randn(1, 2, 3), 20.0)
        tensor([[[0.5000, 0.5000],
                 [0.5000, 0.5000],
                 [0.5000, 0.5000]]])
    """
    _check_equirect(equirect)
    _check_directions("directions", directions, min_ndim=2)
    _check_same_device("equirect", equirect, "directions", directions)
    _split_batch(equirect.shape[0], directions)
    if int(supersample) != supersample or supersample < 1:
        raise ValueError(f"supersample must be a positive integer, got {supersample}")
    _check_finite_directions("directions", directions)
    n_batch, c, height, width = equirect.shape
    k = int(supersample)
    batch_shape = directions.shape[:-1]
    n = _exponent_tensor(exponent, batch_shape, directions).to(torch.float64).reshape(n_batch, -1)
    d = F.normalize(directions.to(torch.float64), dim=-1).reshape(n_batch, -1, 3)
    omega = equirect_directions(height * k, width * k, dtype=torch.float64, device=equirect.device)
    domega = equirect_solid_angle(height * k, width * k, device=equirect.device)
    # sub-texel (a, b) of texel (i, j) is fine texel (i k + a, j k + b)
    omega = omega.view(height, k, width, k, 3).permute(1, 3, 0, 2, 4).reshape(k * k, height * width, 3)
    domega = domega.reshape(height, k, width, k).permute(1, 3, 0, 2).reshape(k * k, height * width)
    texels = height * width
    chunk = max(1, int(chunk_elements) // texels)
    out = torch.empty(n_batch, c, d.shape[1], dtype=torch.float64, device=equirect.device)
    for b in range(n_batch):
        rad = equirect[b].reshape(c, texels).to(torch.float64).T  # (HW, C)
        for start in range(0, d.shape[1], chunk):
            dc = d[b, start : start + chunk]
            nc = n[b, start : start + chunk].unsqueeze(1)
            num = 0
            den = 0
            for sub in range(k * k):
                cos = dc @ omega[sub].T  # (K, HW)
                w = torch.where(cos > 0, torch.exp(nc * torch.log(cos.clamp(min=1e-300))), 0.0)
                w = w * domega[sub]
                num = num + w @ rad
                den = den + w.sum(1, keepdim=True)
            out[b, :, start : start + chunk] = (num / den).T
    return out.reshape(n_batch, c, *batch_shape[1:]).to(equirect.dtype)


PREFILTER_EXPONENTS: tuple[float, ...] = (4.0, 16.0, 64.0, 256.0, 1024.0, 4096.0)
"""Default Phong exponents of the levels of :func:`prefilter_glossy` (six, as nvdiffrec's split sum)."""


class PrefilteredGlossy(NamedTuple):
    """Faces prefiltered by the exact lobe at fixed exponents: what :func:`prefilter_glossy` returns.

    Attributes:
        levels: one ``(N, 2, C, S_k, S_k)`` tensor per exponent, sharper lobes at higher resolution.
        exponents: the Phong exponent of each level, increasing.
        margin: the margin of the faces (and of every level).
    """

    levels: tuple[Tensor, ...]
    exponents: tuple[float, ...]
    margin: float


def _level_size(n: float, face_size: int, max_size: int) -> int:
    # about 16 texels across the box that stands for the lobe, a power of two, at most max_size
    want = 16.0 / math.sqrt(3.0 / (n + 2.0))
    return int(min(max_size, face_size, max(8, 2 ** math.ceil(math.log2(want)))))


def prefilter_glossy(
    faces: Tensor,
    exponents: tuple[float, ...] = PREFILTER_EXPONENTS,
    *,
    max_size: int = 128,
    margin: float = DEFAULT_MARGIN,
    chunk_elements: int = 1 << 22,
) -> PrefilteredGlossy:
    r"""Prefilter a dual-paraboloid map by the exact Phong lobe at a fixed set of exponents.

    The baseline that prefiltering renderers use (nvdiffrec's split sum, Filament, Unreal): for
    each exponent ``n_k`` a pair of faces whose every texel holds the lobe-weighted mean
    radiance around its direction ``R``,
    :math:`\sum_j L_j \max(0, \omega_j \cdot R)^{n_k} d\omega_j / \sum_j \max(0, \omega_j \cdot R)^{n_k} d\omega_j`,
    summed over the texels of ``faces`` that lie on their own hemisphere (inside the unit disc),
    with their exact solid angles. Each level has about 16 texels across the lobe's box, at most
    ``max_size``. :func:`prefiltered_glossy_lookup` reads it. Linear in ``faces``, so
    differentiable with respect to them.

    Args:
        faces: dual-paraboloid environment.
        exponents: the levels' Phong exponents, increasing.
        max_size: largest level resolution.
        margin: the margin the faces were made with (the levels get the same).
        chunk_elements: lobe weights held at once (memory ≈ 8 bytes × this).

    Returns:
        A :class:`PrefilteredGlossy`.

    Shape:
        - faces: :math:`(N, 2, C, S, S)`
        - levels: :math:`(N, 2, C, S_k, S_k)` each

    Example:
        >>> faces = torch.full((1, 2, 3, 64, 64), 0.5)
        >>> pre = prefilter_glossy(faces, (4.0, 64.0))
        >>> [tuple(lv.shape) for lv in pre.levels]
        [(1, 2, 3, 32, 32), (1, 2, 3, 64, 64)]
        >>> torch.allclose(pre.levels[1], torch.full_like(pre.levels[1], 0.5))
        True

    Note:
        The rebuild costs ``O(level texels × face texels)`` per level — seconds for 256² faces,
        which is why renderers prefilter offline or once per capture; the levels are fixed, so
        exponents between them are interpolated and exponents beyond the last are clamped to it.
    """
    _check_faces(faces)
    extent = _check_margin(margin)
    ns = tuple(float(n) for n in exponents)
    if not ns or any(not math.isfinite(n) or n < 0 for n in ns) or any(b <= a for a, b in zip(ns, ns[1:])):
        raise ValueError(f"exponents must be finite, >= 0 and increasing, got {exponents}")
    if int(max_size) != max_size or max_size < 1:
        raise ValueError(f"max_size must be a positive integer, got {max_size}")
    n_batch, _, c, size, _ = faces.shape
    dev = faces.device
    # float32 faces are filtered in float32 (cos^n to ~n × 6e-8 relative), float64 ones in float64
    dt = torch.float64 if faces.dtype == torch.float64 else torch.float32
    # source texels: both faces, inside the unit disc (their own hemisphere), as sums of
    # [L dω, dω] and dω-weighted directions; wide lobes read them pooled p × p
    uv = _face_texel_centres(size, extent, torch.float64, dev)
    own = ((uv * uv).sum(-1) <= 1.0).to(torch.float64)
    dw = face_texel_solid_angle(size, margin=margin, device=dev) * own  # (S, S)
    om = torch.stack([paraboloid_to_direction(uv, 0), paraboloid_to_direction(uv, 1)]) * dw[..., None]
    lw = torch.cat([faces.to(torch.float64), torch.ones_like(faces[:, :, :1], dtype=torch.float64)], 2) * dw
    sources: dict[int, tuple[Tensor, Tensor]] = {}

    def pooled(p: int) -> tuple[Tensor, Tensor]:
        # (directions (J, 3), [L dω, dω] (N, J, C + 1)) of the p × p-pooled sources
        if p not in sources:
            w = F.avg_pool2d(dw[None], p).flatten() if p > 1 else dw.flatten()
            d = F.avg_pool2d(om.permute(0, 3, 1, 2), p) if p > 1 else om.permute(0, 3, 1, 2)
            r = F.avg_pool2d(lw.flatten(0, 2), p).unflatten(0, lw.shape[:3]) if p > 1 else lw
            keep = (w > 0).repeat(2)
            d = F.normalize(d.permute(0, 2, 3, 1).reshape(-1, 3), dim=-1)[keep]
            r = r.permute(0, 1, 3, 4, 2).reshape(n_batch, -1, c + 1)[:, keep]
            sources[p] = (d.to(dt), r.to(dt))
        return sources[p]

    levels = []
    for n in ns:
        s = _level_size(n, size, int(max_size))
        # source texels of at most a quarter of the lobe's box half-width (about 2 rad per face unit)
        p = 1
        while size % (2 * p) == 0 and size // (2 * p) >= 16.0 * extent / math.sqrt(3.0 / (n + 2.0)):
            p *= 2
        omega, rad = pooled(p)
        # sources beyond this angle from every target of a tile weigh below e^-32 of the peak
        cut = math.acos(math.exp(-32.0 / n)) if n > 0 else math.pi
        tile = min(s, 16)
        tuv = _face_texel_centres(s, extent, torch.float64, dev)
        targets = torch.stack([paraboloid_to_direction(tuv, 0), paraboloid_to_direction(tuv, 1)])  # (2, s, s, 3)
        targets = targets.reshape(2, s // tile, tile, s // tile, tile, 3).permute(0, 1, 3, 2, 4, 5)
        targets = targets.reshape(-1, tile * tile, 3)  # tiles of texels: nearby directions
        out = torch.empty(n_batch, targets.shape[0], tile * tile, c, dtype=dt, device=dev)
        for k, tk in enumerate(targets):
            centre = F.normalize(tk.mean(0), dim=0)
            reach = math.acos(float((tk @ centre).min().clamp(-1, 1))) + cut
            src = slice(None) if reach >= math.pi else (omega.to(torch.float64) @ centre >= math.cos(reach))
            tk = tk.to(dt)
            for start in range(0, tk.shape[0], max(1, int(chunk_elements) // omega.shape[0])):
                w = (tk[start:] @ omega[src].T).clamp_(min=0).pow_(n)  # (K, sources)
                acc = w @ rad[:, src]  # (N, K, C + 1)
                out[:, k, start:] = acc[..., :c] / acc[..., c:]
        out = out.reshape(n_batch, 2, s // tile, s // tile, tile, tile, c).permute(0, 1, 6, 2, 4, 3, 5)
        levels.append(out.reshape(n_batch, 2, c, s, s).to(faces.dtype).contiguous())
    return PrefilteredGlossy(tuple(levels), ns, float(margin))


def _sample_faces(faces: Tensor, face: Tensor, uv: Tensor, extent: float) -> Tensor:
    # bilinear sample of (N, 2, C, S, S) at face coordinates uv (N, K, 2) on face (N, K): (N, C, K)
    n_batch, _, c, size, _ = faces.shape
    flat = faces.reshape(n_batch, 2, c, -1).permute(0, 2, 1, 3).reshape(n_batch, c, -1)
    px = (uv[..., 0] / extent + 1) * 0.5 * size - 0.5
    py = (1 - uv[..., 1] / extent) * 0.5 * size - 0.5
    x0, y0 = px.detach().floor(), py.detach().floor()
    fx, fy = px - x0, py - y0
    x0, y0 = x0.long(), y0.long()
    acc = 0
    for dy, wy in ((0, 1 - fy), (1, fy)):
        yi = (y0 + dy).clamp(0, size - 1)
        for dx, wx in ((0, 1 - fx), (1, fx)):
            xi = (x0 + dx).clamp(0, size - 1)
            idx = (face * size + yi) * size + xi
            acc = acc + flat.gather(2, idx.unsqueeze(1).expand(n_batch, c, -1)) * (wx * wy).unsqueeze(1)
    return acc


def prefiltered_glossy_lookup(
    prefiltered: PrefilteredGlossy, directions: Tensor, exponent: Tensor | float
) -> Tensor:
    r"""Glossy lookup from faces prefiltered at fixed exponents (the split-sum baseline).

    Samples each level bilinearly at the direction (in the face of the direction; the margin
    holds the other hemisphere near the seam) and interpolates linearly between the two levels
    whose exponents bracket ``exponent`` in ``log(n + 2)``; exponents outside the levels' range
    take the nearest level. Differentiable with respect to the levels and the exponent.

    Args:
        prefiltered: what :func:`prefilter_glossy` returned.
        directions: lookup directions.
        exponent: Phong exponents, broadcastable to ``directions.shape[:-1]``.

    Returns:
        Filtered radiance, dtype of the levels.

    Shape:
        - directions: :math:`(N, *, 3)`
        - output: :math:`(N, C, *)`

    Example:
        >>> pre = prefilter_glossy(torch.full((1, 2, 3, 16, 16), 2.0), (4.0, 64.0))
        >>> out = prefiltered_glossy_lookup(pre, torch.randn(1, 5, 3), 20.0)
        >>> out.shape, torch.allclose(out, torch.full_like(out, 2.0))
        (torch.Size([1, 3, 5]), True)
    """
    if not isinstance(prefiltered, PrefilteredGlossy):
        raise TypeError(f"prefiltered must be what prefilter_glossy returned, got {type(prefiltered).__name__}")
    first = prefiltered.levels[0]
    extent = _check_margin(prefiltered.margin)
    _check_directions("directions", directions, min_ndim=2)
    _check_same_device("prefiltered.levels", first, "directions", directions)
    _split_batch(first.shape[0], directions)
    _check_finite_directions("directions", directions)
    n_batch, c = first.shape[0], first.shape[2]
    batch_shape = directions.shape[:-1]
    n = _exponent_tensor(exponent, batch_shape, directions).reshape(n_batch, -1)
    uv, face = direction_to_paraboloid(F.normalize(directions, dim=-1).reshape(n_batch, -1, 3))
    pos = torch.log(torch.tensor(prefiltered.exponents, dtype=n.dtype, device=n.device) + 2)
    t = torch.log(n + 2).clamp(min=float(pos[0]), max=float(pos[-1]))
    k = (torch.searchsorted(pos, t.detach().contiguous(), right=True) - 1).clamp(0, max(0, len(pos) - 2))
    frac = (t - pos[k]) / (pos[(k + 1).clamp(max=len(pos) - 1)] - pos[k]).clamp(min=1e-30)
    samples = torch.stack([_sample_faces(lv, face, uv, extent) for lv in prefiltered.levels])  # (L, N, C, K)
    lo = samples.gather(0, k.unsqueeze(0).unsqueeze(2).expand(1, n_batch, c, -1))[0]
    hi = samples.gather(0, (k + 1).clamp(max=len(pos) - 1).unsqueeze(0).unsqueeze(2).expand(1, n_batch, c, -1))[0]
    out = lo + (hi - lo) * frac.unsqueeze(1)
    return out.reshape(n_batch, c, *batch_shape[1:])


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
    """
    if isinstance(roughness, (str, bytes)) or (isinstance(roughness, Tensor) and roughness.is_complex()):
        kind = f"dtype {roughness.dtype}" if isinstance(roughness, Tensor) else type(roughness).__name__
        got = kind if isinstance(roughness, Tensor) else f"{kind} {roughness!r}"
        raise TypeError(f"roughness must be a real number or tensor, got {got}")
    a = torch.as_tensor(roughness)
    if not a.is_floating_point():
        a = a.to(torch.get_default_dtype())
    if _checking_values(a):
        bad = ~(a > 0)
        if bool(bad.any()):
            raise ValueError(f"roughness must be > 0 everywhere, got {a[bad].flatten()[0].item()}")
    if model == "ggx":
        q = float(cutoff)
        if not 0 < q < 1:
            raise ValueError(f"cutoff must be in (0, 1), got {cutoff}")
        a = a * math.sqrt((-math.log1p(-q) - q) / q)
    elif model != "beckmann":
        raise ValueError(f"model must be 'beckmann' or 'ggx', got {model!r}")
    return (0.5 / (a * a) - 0.5).clamp(min=0.0)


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
    """
    _check_directions("view", view)
    _check_directions("normal", normal)
    _check_same_device("view", view, "normal", normal)
    try:
        torch.broadcast_shapes(view.shape, normal.shape)
    except RuntimeError:
        raise ValueError(
            f"view and normal must have broadcastable shapes, got view {tuple(view.shape)} "
            f"and normal {tuple(normal.shape)}"
        ) from None
    v = F.normalize(view, dim=-1, eps=1e-30)
    # v - 2 (v . n) n / |n|^2: the same as with a normalised n, in fewer passes over the pixels
    n2 = (normal * normal).sum(-1, keepdim=True).clamp(min=1e-60)
    return torch.addcmul(v, (v * normal).sum(-1, keepdim=True) * (-2.0 / n2), normal)


def render_glossy(
    faces: Tensor,
    normals: Tensor,
    view_dirs: Tensor,
    exponent: Tensor | float,
    *,
    margin: float = DEFAULT_MARGIN,
    boxes: int = 1,
) -> Tensor:
    r"""Render glossy reflections of the environment on surfaces given per pixel by their normals.

    ``glossy_lookup(faces, reflect(view_dirs, normals), exponent)``: one SAT rebuild of both faces
    and one box lookup per pixel. The reflection is computed inside the lookup operator (the same
    arithmetic as :func:`reflect`, and its adjoint for the normals), unless ``view_dirs`` requires
    a gradient: then :func:`reflect` runs as tensor ops first.
    Differentiable with respect to ``faces``, ``normals`` (e.g. a normal map), ``exponent`` (per
    pixel; use :func:`roughness_to_exponent` for a roughness) and ``view_dirs``.

    Args:
        faces: dual-paraboloid environment.
        normals: surface normal per pixel.
        view_dirs: eye-to-surface directions, broadcastable to ``normals``.
        exponent: Phong exponents, broadcastable to ``(N, H, W)``.
        margin: the margin the faces were made with.
        boxes: boxes per lookup (see :func:`glossy_lookup`).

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
    """
    _check_directions("normals", normals)
    if normals.ndim != 4:
        raise ValueError(f"normals must have shape (N, H, W, 3), got {tuple(normals.shape)}")
    _check_directions("view_dirs", view_dirs)
    _check_same_device("normals", normals, "view_dirs", view_dirs)
    try:
        shape = torch.broadcast_shapes(view_dirs.shape, normals.shape)
    except RuntimeError:
        shape = None
    if shape != normals.shape:
        raise ValueError(f"view_dirs must broadcast to normals {tuple(normals.shape)}, got {tuple(view_dirs.shape)}")
    _check_finite_directions("normals", normals)
    _check_finite_directions("view_dirs", view_dirs)
    if (view_dirs.requires_grad and torch.is_grad_enabled()) or _func.transformed():
        return glossy_lookup(faces, reflect(view_dirs, normals), exponent, margin=margin, boxes=boxes)
    # the reflection is computed inside the lookup operator (same arithmetic as reflect)
    n = _checked_lookup_args(faces, normals, exponent, margin, boxes, "normals", finite_checked=True)
    # one view for the whole image when view_dirs does not vary over (H, W) (shapes, not strides:
    # a vmapped tensor has none)
    vd = view_dirs.reshape((1,) * (4 - view_dirs.dim()) + tuple(view_dirs.shape))
    one_view = vd.shape[1] == 1 and vd.shape[2] == 1
    v = torch.broadcast_to(vd if one_view else view_dirs, (normals.shape[0], 1, 1, 3) if one_view else normals.shape)
    v = v.reshape(v.shape[0], -1, 3)
    return _glossy_lookup(faces, normals, n, margin, boxes, both_faces=False, view=v)


class EquirectToParaboloid(nn.Module):
    """Module twin of :func:`equirect_to_paraboloid`.

    Args:
        size: face resolution.
        margin: band beyond the unit disc.
        supersample: sub-samples per texel and axis.

    Example:
        >>> warp = EquirectToParaboloid(8)
        >>> warp
        EquirectToParaboloid(size=8, margin=0.25, supersample=2)
        >>> warp(torch.rand(1, 3, 8, 16)).shape
        torch.Size([1, 2, 3, 8, 8])
    """

    def __init__(self, size: int, margin: float = DEFAULT_MARGIN, supersample: int = 2) -> None:
        super().__init__()
        self.size, self.margin, self.supersample = int(size), float(margin), int(supersample)

    def forward(self, equirect: Tensor) -> Tensor:
        """Warp ``equirect`` ``(N, C, H, 2H)`` to faces ``(N, 2, C, S, S)``."""
        return equirect_to_paraboloid(equirect, self.size, margin=self.margin, supersample=self.supersample)

    def extra_repr(self) -> str:
        """Describe the settings."""
        return f"size={self.size}, margin={self.margin}, supersample={self.supersample}"


class GlossyRenderer(nn.Module):
    """Module twin of :func:`render_glossy`, taking an exponent or a roughness.

    Args:
        margin: the margin of the faces it will be given.
        roughness_model: ``None`` (``forward`` takes Phong exponents), ``"beckmann"`` or ``"ggx"``
            (``forward`` takes a roughness α, converted by :func:`roughness_to_exponent`).
        cutoff: GGX cutoff for :func:`roughness_to_exponent`.
        boxes: boxes per lookup (see :func:`glossy_lookup`).

    Example:
        >>> renderer = GlossyRenderer(roughness_model="ggx")
        >>> renderer
        GlossyRenderer(margin=0.25, roughness_model='ggx', cutoff=0.9, boxes=1)
        >>> faces = torch.rand(1, 2, 3, 16, 16)
        >>> normals = torch.randn(1, 4, 4, 3)
        >>> renderer(faces, normals, torch.tensor([0.0, 0.0, -1.0]), torch.full((1, 4, 4), 0.2)).shape
        torch.Size([1, 3, 4, 4])
    """

    def __init__(
        self,
        margin: float = DEFAULT_MARGIN,
        roughness_model: str | None = None,
        cutoff: float = 0.9,
        boxes: int = 1,
    ) -> None:
        super().__init__()
        if roughness_model not in (None, "beckmann", "ggx"):
            raise ValueError(f"roughness_model must be None, 'beckmann' or 'ggx', got {roughness_model!r}")
        if boxes not in BOX_MIXTURES:
            raise ValueError(f"boxes must be one of {sorted(BOX_MIXTURES)}, got {boxes!r}")
        _check_margin(margin)
        self.margin, self.roughness_model, self.cutoff = float(margin), roughness_model, float(cutoff)
        self.boxes = int(boxes)

    def forward(self, faces: Tensor, normals: Tensor, view_dirs: Tensor, glossiness: Tensor | float) -> Tensor:
        """Render ``(N, C, H, W)``; ``glossiness`` is an exponent or a roughness (see the class)."""
        if self.roughness_model is None:
            exponent = glossiness
        else:
            exponent = roughness_to_exponent(glossiness, self.roughness_model, cutoff=self.cutoff)
        return render_glossy(faces, normals, view_dirs, exponent, margin=self.margin, boxes=self.boxes)

    def extra_repr(self) -> str:
        """Describe the settings."""
        return (
            f"margin={self.margin}, roughness_model={self.roughness_model!r}, cutoff={self.cutoff}, boxes={self.boxes}"
        )
