"""Glossy lookups: a lobe as tents or boxes on the faces, read from summed-area tables."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

import torchsat
from torchsat.envmap._common import (
    _MIN_DEN,
    _MIN_EXPONENT,
    DEFAULT_KERNEL,
    DEFAULT_MARGIN,
    MAX_HALF_ANGLE,
    MIN_BOX_TEXELS,
    _as_exponent,
    _check_kernel,
    _check_margin,
    _checked_lookup_args,
    _kernel_terms,
    _roughness_exponent,
)
from torchsat.envmap.mapping import _texel_solid_angle_cached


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
        TypeError: if ``exponent`` is not a number or a tensor (a string, say).
        RuntimeError: if an exponent is negative or NaN, or ``exponent`` is a complex tensor.

    Example:
        >>> lobe_half_angle(torch.tensor([1.0, 298.0, 0.0]))
        tensor([1.0000, 0.1000, 1.2000])
    """
    return _half_angle(_as_exponent(exponent, "lobe_half_angle"))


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
    m = _check_margin(margin, "seam_band")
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
    exponent: Tensor | float | None = None,
    *,
    margin: float = DEFAULT_MARGIN,
    boxes: int | None = None,
    kernel: str = DEFAULT_KERNEL,
    lobe: str = "phong",
    roughness: Tensor | float | None = None,
) -> Tensor:
    r"""Glossy (lobe-filtered) radiance from a dual-paraboloid environment via summed-area tables.

    Builds float64 tables of ``L · dω`` and ``dω`` of both faces on every call (the environment
    may change every frame) and returns, for each direction ``R``, the ``dω``-weighted mean of
    the environment under a kernel that stands for the lobe around ``R``:

    .. math:: \sum_k c_k \frac{K_k(L\,d\omega)}{K_k(d\omega)}

    with ``K_k`` concentric kernels centred on the images of cones of half-angles
    ``s_k a`` around ``R`` (on a paraboloid face a cone's image is a disc whose centre is not the
    image of ``R``; ``a = sqrt(3 / (n + 2))``, the module docstring's rule):

    - ``kernel="tent"`` (default): separable tents (a tent along ``s`` times a tent along ``t``)
      of half-width the disc's radius, read from second-order tables (9 taps), smooth where the
      lobe fades; with ``(s_k, c_k)`` fitted by least squares to the exact lobe on the face
      (:data:`KERNEL_FITS`).
    - ``kernel="box"``: the disc's bounding square; ``boxes=1`` with the Phong lobe is the paper's
      single box, ``boxes=2, 3`` the :data:`BOX_MIXTURES` (fitted to a Gaussian of equal variance).

    Lobes: ``"phong"``, ``max(0, ω·R)^n`` (``exponent``); ``"ggx"`` and ``"beckmann"``, the
    microfacet distribution ``D`` of roughness ``α`` (``roughness``) under the split-sum
    assumption ``n = v = r``: the lobe around ``R`` is ``D(h · R) max(0, ω·R)`` with
    ``h = (ω + R) / |ω + R|`` (the prefiltered radiance of Karis 2013). For those the cone's base
    half-angle uses ``n = 1 / (2 α²) - 1 / 2`` and its own fitted kernels. Within the seam band
    ``|z| < seam_band(margin)`` the lookup is done in both faces and blended (:func:`seam_band`),
    so the result is continuous across the seam. Differentiable with respect to ``faces``,
    ``directions`` and ``exponent`` / ``roughness``; the result is continuous in all of them.

    It can be compiled with ``torch.compile(fullgraph=True)``; while compiling, the checks of the
    values (finite directions, exponents ``>= 0``) are skipped.

    Args:
        faces: dual-paraboloid environment (module conventions).
        directions: lookup (reflection) directions, need not be unit length.
        exponent: Phong exponents ``n >= 0``, broadcastable to ``directions.shape[:-1]``
            (``lobe="phong"`` only).
        margin: the margin the faces were made with.
        boxes: concentric kernels per lookup, 1, 2 or 3 (default: 3 tents for GGX, else 1).
        kernel: ``"tent"`` or ``"box"``.
        lobe: ``"phong"``, ``"ggx"`` or ``"beckmann"``.
        roughness: microfacet roughness ``α > 0`` (``lobe="ggx"`` or ``"beckmann"``),
            broadcastable to ``directions.shape[:-1]``.

    Returns:
        Filtered radiance, dtype of ``faces``.

    Shape:
        - faces: :math:`(N, 2, C, S, S)`
        - directions: :math:`(N, *, 3)`
        - exponent, roughness: broadcastable to :math:`(N, *)`
        - output: :math:`(N, C, *)`

    Note:
        Cost per lookup: 36 table cells per tent, 16 per box, per concentric kernel (twice
        within the seam band); the tables cost ``O(S²)`` per frame.

    Example:
        >>> faces = torch.full((1, 2, 3, 16, 16), 2.5)
        >>> d = torch.randn(1, 5, 3)
        >>> out = glossy_lookup(faces, d, torch.tensor([[1.0, 10.0, 100.0, 1e3, 1e4]]))
        >>> out.shape, torch.allclose(out, torch.full_like(out, 2.5))
        (torch.Size([1, 3, 5]), True)
        >>> torch.allclose(glossy_lookup(faces, d, 50.0, kernel="box", boxes=3), torch.full((1, 3, 5), 2.5))
        True
        >>> torch.allclose(glossy_lookup(faces, d, lobe="ggx", roughness=0.2), torch.full((1, 3, 5), 2.5))
        True

    Note:
        The table rebuild and all the lookups run in one operator
        (``torch.ops.torchsat._glossy_tent_lookup`` for tents, ``_glossy_lookup`` for boxes, each
        with a registered backward; double backward is not supported): O(1) per direction and
        kernel whatever the exponent, plus the rebuild of the face tables (second-order ones for
        tents). On the CPU it is one fused pass per direction, deterministic for a given thread
        count; on CUDA, MPS and XPU boxes run as ATen ops in chunks of directions
        (``docs/devices.md``) and tents as tensor ops (``_glossy_lookup_composite``). Measured
        frame times: :func:`render_glossy`.
    """
    fn = "glossy_lookup"
    _check_kernel(kernel, lobe, fn)
    exponent = _roughness_exponent(exponent, roughness, lobe, directions, fn)
    n = _checked_lookup_args(faces, directions, exponent, margin, boxes, "directions", fn)
    # torch.compile cannot trace the data-dependent gather of the seam band: look up every
    # direction in both faces there (the same values, about twice the box lookups)
    return _glossy_lookup(
        faces, directions, n, margin, boxes, both_faces=torch.compiler.is_compiling(), kernel=kernel, lobe=lobe
    )


def _glossy_lookup(
    faces: Tensor,
    directions: Tensor,
    n: Tensor,
    margin: float,
    boxes: int | None,
    both_faces: bool,
    view: Tensor | None = None,
    kernel: str = "box",
    lobe: str = "phong",
) -> Tensor:
    """:func:`glossy_lookup` on checked inputs (``n`` broadcast to ``directions.shape[:-1]``).

    One operator (``torch.ops.torchsat._glossy_lookup``) does the SAT rebuild and every lookup, on
    every device (:func:`_glossy_lookup_composite`, the same arithmetic as tensor ops, is the tests'
    reference; ``both_faces`` only matters there). With a ``view`` (``(N, 1, 3)`` or ``(N, P, 3)``,
    no gradient), ``directions`` are normals and the lookups are along ``reflect(view, directions)``,
    computed inside the operator. Tents off the CPU run :func:`_glossy_lookup_composite`.
    """
    if kernel == "tent" and faces.device.type != "cpu":
        if view is not None:
            from torchsat.envmap.shading import reflect

            flat = reflect(view, directions.reshape(directions.shape[0], -1, 3))
            directions = flat.reshape(directions.shape)
        return _glossy_lookup_composite(faces, directions, n, margin, boxes, True, kernel=kernel, lobe=lobe)
    extent = 1.0 + float(margin)
    n_batch, _, c, size, _ = faces.shape
    batch_shape = directions.shape[:-1]
    dtype = directions.dtype if directions.dtype in (torch.float32, torch.float64) else torch.float32
    widths, weights = _kernel_terms(kernel, lobe, boxes)
    op = torch.ops.torchsat._glossy_tent_lookup if kernel == "tent" else torch.ops.torchsat._glossy_lookup
    out, _table = op(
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


def _tent_table(faces: Tensor, extent: float) -> Tensor:
    """Second-order tables of [dω, L·dω] per face: (N, 2, C+1, S+2, S+2), float64 (cpu/glossy_tent.h)."""
    n_batch, _, c, size, _ = faces.shape
    w = _solid_angle(size, extent).to(faces.device)
    x = torch.cat([w.expand(n_batch, 2, 1, size, size), faces.to(torch.float64) * w], dim=2)
    f1 = F.pad(x.cumsum(-1).cumsum(-2), (1, 0, 1, 0))  # nodes 0..S
    f1 = torch.cat([f1, f1[..., -1:]], -1)  # node S + 1 = node S (zero data off the face)
    f1 = torch.cat([f1, f1[..., -1:, :]], -2)
    cell = 0.25 * ((f1[..., 1:, 1:] + f1[..., :-1, 1:]) + (f1[..., 1:, :-1] + f1[..., :-1, :-1]))
    return F.pad(cell.cumsum(-1).cumsum(-2), (1, 0, 1, 0))


def _tent_axis(p: Tensor, size: int) -> tuple[Tensor, Tensor]:
    # F2 is 0 below node 0 and linear beyond node S (extrapolated from nodes S, S + 1)
    p = p.clamp(min=0.0)
    i = torch.where(p < size, p.floor(), torch.full_like(p, float(size)))
    return i.long(), p - i


def _tent_composite(faces: Tensor, directions: Tensor, n: Tensor, margin: float, widths, weights) -> Tensor:
    """The tent lookups of :func:`glossy_lookup` as tensor ops, every direction in both faces."""
    extent = 1.0 + float(margin)
    n_batch, _, c, size, _ = faces.shape
    batch_shape = directions.shape[:-1]
    tab = _tent_table(faces, extent)
    m = size + 2
    flat = tab.permute(0, 2, 1, 3, 4).reshape(n_batch, c + 1, 2 * m * m)
    d = F.normalize(directions.to(torch.float64), dim=-1, eps=1e-30).reshape(n_batch, -1, 3)
    x, y, z = d.unbind(-1)
    az = z.abs()
    own = (z < 0).long()
    w_own = _front_weight(az, seam_band(margin))
    k = size / (2 * extent)
    texel = 1.0 / k
    a = _half_angle(n.reshape(n_batch, -1).to(torch.float64))
    res = 0
    for zf, face, w_face in ((az, own, w_own), (-az, 1 - own, 1 - w_own)):
        for s_k, c_k in zip(widths, weights):
            ak = a * s_k if s_k == 1.0 else (a * s_k).clamp(max=MAX_HALF_ANGLE)
            inv = 1.0 / (zf + torch.cos(ak)).clamp(min=_MIN_DEN)
            hs = torch.sin(ak) * inv
            h = (hs * hs - 0.5 * texel * texel).clamp(min=(4 * MIN_BOX_TEXELS * texel) ** 2).sqrt() * k
            cx, cy = x * inv * k + 0.5 * size, 0.5 * size - y * inv * k
            valid = (cx - h < size) & (cx + h > 0) & (cy - h < size) & (cy + h > 0) & (w_face > 0)
            val = 0
            for da, ca in ((-1, 1.0), (0, -2.0), (1, 1.0)):
                ix, fx = _tent_axis(cx + da * h, size)
                for db, cb in ((-1, 1.0), (0, -2.0), (1, 1.0)):
                    iy, fy = _tent_axis(cy + db * h, size)
                    for ox, gx in ((0, 1 - fx), (1, fx)):
                        for oy, gy in ((0, 1 - fy), (1, fy)):
                            idx = (face * m + iy + oy) * m + ix + ox
                            cell = flat.gather(2, idx.unsqueeze(1).expand(-1, c + 1, -1))
                            val = val + (ca * cb) * (gx * gy).unsqueeze(1) * cell
            ok = valid & (val[:, 0] > 0)
            ratio = val[:, 1:] / torch.where(ok, val[:, 0], 1.0).unsqueeze(1)
            res = res + torch.where(ok.unsqueeze(1), ratio * (c_k * w_face).unsqueeze(1), 0.0)
    return res.reshape(n_batch, c, *batch_shape[1:]).to(faces.dtype)


def _glossy_lookup_composite(
    faces: Tensor,
    directions: Tensor,
    n: Tensor,
    margin: float,
    boxes: int | None,
    both_faces: bool,
    kernel: str = "box",
    lobe: str = "phong",
) -> Tensor:
    """:func:`glossy_lookup` as tensor ops, on checked inputs (``n`` broadcast to ``directions.shape[:-1]``).

    Tents always look every direction up in both faces (weight 0 outside the seam band). For
    boxes, the lookups in the other face, needed within the seam band only, are done for the directions
    in the band (gathered, eager) or, with ``both_faces``, for all directions with weight 0
    outside the band (no data-dependent shapes, for ``torch.compile(fullgraph=True)``).
    """
    widths, weights = _kernel_terms(kernel, lobe, boxes)
    if kernel == "tent":
        return _tent_composite(faces, directions, n, margin, widths, weights)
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
