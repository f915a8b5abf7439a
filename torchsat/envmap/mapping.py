"""Dual-paraboloid mapping, texel solid angles and the equirectangular <-> paraboloid warps."""

from __future__ import annotations

import functools
import math

import kornia.geometry.transform as KT
import torch
import torch.nn.functional as F
from torch import Tensor

from torchsat import _checks
from torchsat.envmap._common import (
    DEFAULT_MARGIN,
    _check_directions,
    _check_equirect,
    _check_faces,
    _check_floating,
    _check_margin,
    _check_same_device,
    _split_batch,
)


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

    Note:
        Elementwise: a normalisation and a division per direction.
    """
    _check_directions("directions", directions, "direction_to_paraboloid")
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

    Note:
        Elementwise: a few tensor ops per coordinate pair.
    """
    fn = "paraboloid_to_direction"
    _check_floating("uv", uv, fn)
    if uv.ndim < 1 or uv.shape[-1] != 2:
        _checks.fail(fn, f"expected uv of shape (..., 2), but got {list(uv.shape)}")
    face = torch.as_tensor(face, device=uv.device)
    bad = (face != 0) & (face != 1)
    if bool(bad.any()):
        first = face[bad].flatten()[0].item()
        _checks.fail(fn, f"expected face to be 0 (front, z >= 0) or 1 (back, z < 0) everywhere, but got {first}")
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

    Note:
        Closed form, four corner terms per texel, computed once per size and margin (cached) and
        then copied to dtype and device.
    """
    fn = "face_texel_solid_angle"
    size = _checks.whole(size, "size", fn)
    extent = _check_margin(margin, fn)
    return _texel_solid_angle_cached(size, extent).to(dtype=dtype, device=device)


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

    Note:
        Closed form, one direction per texel.
    """
    height = _checks.whole(height, "height", "equirect_directions")
    width = 2 * height if width is None else _checks.whole(width, "width", "equirect_directions")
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

    Note:
        Closed form, one value per row, expanded (a view) across the columns before the dtype cast.
    """
    height = _checks.whole(height, "height", "equirect_solid_angle")
    width = 2 * height if width is None else _checks.whole(width, "width", "equirect_solid_angle")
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

    Note:
        One bilinear sample (four texel reads) per direction, through kornia's remap.
    """
    fn = "sample_equirect"
    _check_equirect(equirect, fn)
    _check_directions("directions", directions, fn, min_ndim=2)
    _check_same_device("equirect", equirect, "directions", directions, fn)
    _split_batch(equirect.shape[0], directions, fn)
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

    Note:
        2 S² supersample² bilinear samples of the equirectangular map (kornia's remap) and, for
        supersample > 1, an average pooling per face; tensor ops, no table.
    """
    fn = "equirect_to_paraboloid"
    _check_equirect(equirect, fn)
    extent = _check_margin(margin, fn)
    size, k = _checks.whole(size, "size", fn), _checks.whole(supersample, "supersample", fn)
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

    Note:
        One bilinear sample of each face per output texel (both faces are sampled, the hemisphere
        picks one).
    """
    fn = "paraboloid_to_equirect"
    _check_faces(faces, fn)
    extent = _check_margin(margin, fn)
    _checks.whole(height, "height", fn)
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
