"""Reference and baseline glossy lookups: brute-force integration, a mip-map pyramid, prefiltered levels."""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor

from torchsat import _checks
from torchsat.envmap._common import (
    DEFAULT_MARGIN,
    _check_directions,
    _check_equirect,
    _check_faces,
    _check_finite_directions,
    _check_kernel,
    _check_margin,
    _check_same_device,
    _exponent_tensor,
    _roughness_exponent,
    _split_batch,
)
from torchsat.envmap.lookup import _lobe_boxes
from torchsat.envmap.mapping import (
    _face_texel_centres,
    direction_to_paraboloid,
    equirect_directions,
    equirect_solid_angle,
    face_texel_solid_angle,
    paraboloid_to_direction,
)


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

    Note:
        Builds the pyramid at every call (4/3 of the faces' texels), then 8 gathers per direction
        (two levels, four texels each) through tensor ops: 97 ms for bench_glossy.py's 512² frame on
        2 cores of an AMD EPYC, 8x torchsat's avx2 lookup (docs/benchmarks.md).
    """
    fn = "mipmap_glossy_lookup"
    _check_faces(faces, fn)
    extent = _check_margin(margin, fn)
    _check_directions("directions", directions, fn, min_ndim=2)
    _check_same_device("faces", faces, "directions", directions, fn)
    _split_batch(faces.shape[0], directions, fn)
    n_batch, _, c, size, _ = faces.shape
    if size & (size - 1):
        _checks.fail(fn, f"expected faces of a power-of-two size S, but got S = {size}")
    _check_finite_directions("directions", directions, fn)
    batch_shape = directions.shape[:-1]
    n = _exponent_tensor(exponent, batch_shape, directions, fn)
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


def _lobe_weight(cos: Tensor, param: Tensor, lobe: str) -> Tensor:
    """Lobe value at ``cos = ω·R`` (``param``: the exponent, or the roughness α), up to a constant factor."""
    pos = cos > 0
    c = cos.clamp(min=1e-300)
    if lobe == "phong":
        return torch.where(pos, torch.exp(param * torch.log(c)), 0.0)
    # split sum, n = v = r: h · R = cos(θ / 2) = sqrt((1 + ω·R) / 2), weight D(h) (n · l)
    ch2 = (0.5 * (1 + cos)).clamp(min=1e-300)
    a2 = param * param
    if lobe == "ggx":
        d = a2 / (ch2 * (a2 - 1) + 1) ** 2
    else:
        d = torch.exp((ch2 - 1) / (ch2 * a2)) / (a2 * ch2 * ch2)
    return torch.where(pos, d * c, 0.0)


def brute_force_glossy(
    equirect: Tensor,
    directions: Tensor,
    exponent: Tensor | float | None = None,
    *,
    supersample: int = 1,
    chunk_elements: int = 1 << 22,
    lobe: str = "phong",
    roughness: Tensor | float | None = None,
) -> Tensor:
    r"""Reference glossy lookup: the lobe integrated over every equirectangular texel.

    .. math:: \frac{\sum_j L_j\, w(\omega_j)\, d\omega_j}{\sum_j w(\omega_j)\, d\omega_j}

    with the Phong lobe ``w = max(0, ω·R)^n``, or for ``lobe="ggx"`` / ``"beckmann"`` the split-sum
    lobe ``w = D(h · R) max(0, ω·R)``, ``h = (ω + R) / |ω + R|`` (``n = v = r``), where
    ``D_GGX(c) = α² / (π (c² (α² - 1) + 1)²)`` and ``D_Beckmann(c) = exp((c² - 1) / (c² α²)) /
    (π α² c⁴)``; in float64, with ``ω_j`` the texel centres and ``dω_j`` the exact texel solid angles
    (:func:`equirect_solid_angle`); with ``supersample = k`` each texel is split into ``k × k``
    sub-texels carrying its radiance (for sharp lobes). The lookups are processed in chunks of
    about ``chunk_elements`` lobe weights, so memory stays bounded; the cost is
    ``O(lookups × H × W × k²)``.

    Args:
        equirect: equirectangular environment.
        directions: lookup directions.
        exponent: Phong exponents, broadcastable to ``directions.shape[:-1]`` (``lobe="phong"``).
        supersample: sub-texels per texel and axis.
        chunk_elements: lobe weights held at once (memory ≈ 8 bytes × 3 × this).
        lobe: ``"phong"``, ``"ggx"`` or ``"beckmann"``.
        roughness: microfacet roughness ``α > 0``, broadcastable to ``directions.shape[:-1]``
            (``lobe="ggx"`` or ``"beckmann"``).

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
        >>> brute_force_glossy(env, torch.randn(1, 2, 3), lobe="ggx", roughness=0.3)[0, 0]
        tensor([0.5000, 0.5000])

    Note:
        O(directions × texels × supersample²) float64 work, in chunks of ``chunk_elements``
        weights: a reference for accuracy studies, not a renderer (bench_glossy.py: 4.68 s for a
        512² frame over the 1024×512 map, timed on 256 pixels and scaled, on 2 cores of an AMD
        EPYC).
    """
    fn = "brute_force_glossy"
    _check_kernel("box", lobe, fn)
    _check_equirect(equirect, fn)
    _check_directions("directions", directions, fn, min_ndim=2)
    _check_same_device("equirect", equirect, "directions", directions, fn)
    _split_batch(equirect.shape[0], directions, fn)
    k = _checks.whole(supersample, "supersample", fn)
    _check_finite_directions("directions", directions, fn)
    n_batch, c, height, width = equirect.shape
    batch_shape = directions.shape[:-1]
    _roughness_exponent(exponent, roughness, lobe, directions, fn)  # which argument goes with the lobe
    param = exponent if lobe == "phong" else roughness
    n = _exponent_tensor(param, batch_shape, directions, fn).to(torch.float64).reshape(n_batch, -1)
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
                w = _lobe_weight(cos, nc, lobe) * domega[sub]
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

    Example:
        >>> pre = prefilter_glossy(torch.ones(1, 2, 3, 16, 16), (4.0, 64.0))
        >>> pre.exponents, [tuple(level.shape) for level in pre.levels]
        ((4.0, 64.0), [(1, 2, 3, 16, 16), (1, 2, 3, 16, 16)])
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
        The rebuild costs ``O(level texels × face texels)`` per level — 91–155 s per shipped map
        with 256² faces on 2 cores of an AMD EPYC (``docs/design/glossy.md``), which is why
        renderers prefilter offline or once per capture; the levels are fixed, so exponents
        between them are interpolated and exponents beyond the last are clamped to it.
    """
    fn = "prefilter_glossy"
    _check_faces(faces, fn)
    extent = _check_margin(margin, fn)
    ns = tuple(float(n) for n in exponents)
    if not ns or any(not math.isfinite(n) or n < 0 for n in ns) or any(b <= a for a, b in zip(ns, ns[1:])):
        _checks.fail(fn, f"expected exponents to be finite, >= 0 and increasing, but got {exponents}")
    _checks.whole(max_size, "max_size", fn)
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

    Note:
        One bilinear sample of every level per direction (six levels by default) through tensor ops;
        the cost is in prefilter_glossy, once per environment.
    """
    fn = "prefiltered_glossy_lookup"
    if not isinstance(prefiltered, PrefilteredGlossy):
        _checks.fail_type(
            fn, f"expected prefiltered to be what prefilter_glossy returned, but got {type(prefiltered).__name__}"
        )
    first = prefiltered.levels[0]
    extent = _check_margin(prefiltered.margin, fn)
    _check_directions("directions", directions, fn, min_ndim=2)
    _check_same_device("prefiltered.levels", first, "directions", directions, fn)
    _split_batch(first.shape[0], directions, fn)
    _check_finite_directions("directions", directions, fn)
    n_batch, c = first.shape[0], first.shape[2]
    batch_shape = directions.shape[:-1]
    n = _exponent_tensor(exponent, batch_shape, directions, fn).reshape(n_batch, -1)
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
