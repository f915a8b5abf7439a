"""Tests for torchsat.envmap (dual-paraboloid maps, glossy lookups) and torchsat.io."""

from __future__ import annotations

import functools
import math
import subprocess
import sys
from importlib.resources import files

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from scipy import integrate

from torchsat import envmap as E
from torchsat.io import read_image, srgb_decode, srgb_encode, tonemap, write_image

DATA = files("torchsat") / "data"
F64 = torch.float64


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def rand_dirs(n: int, seed: int, batch: int = 1) -> torch.Tensor:
    return F.normalize(torch.randn(batch, n, 3, dtype=F64, generator=gen(seed)), dim=-1)


def unit(*v: float) -> torch.Tensor:
    return F.normalize(torch.tensor(v, dtype=F64), dim=0)


def rel_err(x: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """Per-lookup relative L1 error over channels, (N, C, P) -> (N, P)."""
    return (x - ref).abs().sum(1) / ref.abs().sum(1)


# ------------------------------------------------------------------------------------------------
# mapping
# ------------------------------------------------------------------------------------------------
def test_direction_paraboloid_round_trip() -> None:
    d = torch.randn(4, 500, 3, dtype=F64, generator=gen(0)) * 3
    uv, face = E.direction_to_paraboloid(d)
    assert uv.shape == (4, 500, 2) and face.shape == (4, 500) and face.dtype == torch.int64
    assert torch.equal(face, (d[..., 2] < 0).long())
    assert (uv.norm(dim=-1) <= 1 + 1e-12).all()
    back = E.paraboloid_to_direction(uv, face)
    torch.testing.assert_close(back, F.normalize(d, dim=-1), rtol=0, atol=1e-14)


def test_paraboloid_direction_round_trip_with_margin() -> None:
    uv = (torch.rand(1000, 2, dtype=F64, generator=gen(1)) * 2 - 1) * 1.25
    for face in (0, 1):
        d = E.paraboloid_to_direction(uv, face)
        torch.testing.assert_close(d.norm(dim=-1), torch.ones(1000, dtype=F64), rtol=0, atol=1e-14)
        uv2, face2 = E.direction_to_paraboloid(d)
        inside = uv.norm(dim=-1) < 1 - 1e-9
        assert (face2[inside] == face).all() and (face2[uv.norm(dim=-1) > 1 + 1e-9] == 1 - face).all()
        torch.testing.assert_close(uv2[inside], uv[inside], rtol=0, atol=1e-13)
        # beyond the disc the point is the inversion r -> 1/r of the same point on the other face
        outside = ~inside
        inv = uv[outside] / (uv[outside] ** 2).sum(-1, keepdim=True)
        torch.testing.assert_close(uv2[outside], inv, rtol=0, atol=1e-13)


def test_rim_points_coincide_on_both_faces() -> None:
    phi = torch.rand(100, dtype=F64, generator=gen(2)) * 2 * math.pi
    uv = torch.stack([phi.cos(), phi.sin()], -1)
    torch.testing.assert_close(E.paraboloid_to_direction(uv, 0), E.paraboloid_to_direction(uv, 1), atol=1e-15, rtol=0)


def test_face_texel_solid_angle_exact_on_square() -> None:
    w = E.face_texel_solid_angle(16, margin=0.25)
    assert w.shape == (16, 16) and w.dtype == F64 and (w > 0).all()
    total, _ = integrate.dblquad(lambda y, x: 4 / (1 + x * x + y * y) ** 2, -1.25, 1.25, -1.25, 1.25, epsabs=1e-13)
    assert abs(float(w.sum()) - total) < 1e-12
    # one texel against quadrature (top-left corner: s in [-1.25, -1.09375], t in [1.09375, 1.25])
    t0, _ = integrate.dblquad(lambda y, x: 4 / (1 + x * x + y * y) ** 2, -1.25, -1.09375, 1.09375, 1.25, epsabs=1e-14)
    assert abs(float(w[0, 0]) - t0) < 1e-14
    torch.testing.assert_close(w, w.flip(0))
    torch.testing.assert_close(w, w.T)


def test_faces_integrate_to_four_pi() -> None:
    # both unit discs, with the texels straddling the rim cut by 8x8 supersampled coverage
    size, k = 128, 8
    w = E.face_texel_solid_angle(size, margin=0.25)
    uv = E.mapping._face_texel_centres(size, 1.25, F64, None, supersample=k)
    cover = F.avg_pool2d(((uv**2).sum(-1) <= 1).to(F64)[None, None], k)[0, 0]
    assert abs(2 * float((w * cover).sum()) - 4 * math.pi) < 1e-4
    # a face with a huge margin covers the whole sphere but 4 pi / (1 + M²) near its far pole
    big = E.face_texel_solid_angle(64, margin=999.0)
    assert 4 * math.pi - float(big.sum()) < 4 * math.pi / (1 + 1000.0**2) * 1.3
    assert float(big.sum()) < 4 * math.pi


def test_equirect_conventions() -> None:
    d = E.equirect_directions(8, dtype=F64)
    assert d.shape == (8, 16, 3)
    torch.testing.assert_close(d.norm(dim=-1), torch.ones(8, 16, dtype=F64))
    assert (d[0, :, 1] > 0.98).all() and (d[-1, :, 1] < -0.98).all()  # row 0 near +y
    mid = E.equirect_directions(2, 4, dtype=F64)  # texel centres at phi = -3/4 pi, -pi/4, pi/4, 3/4 pi
    torch.testing.assert_close(mid[0, 1], unit(-1, math.sqrt(2), -1))  # left of the centre: -x, -z
    torch.testing.assert_close(mid[0, 2], unit(1, math.sqrt(2), -1))  # right of the centre: +x, -z
    w = E.equirect_solid_angle(8)
    assert abs(float(w.sum()) - 4 * math.pi) < 1e-13
    with pytest.raises(RuntimeError, match=r"equirect_directions\(\): expected height to be a positive integer"):
        E.equirect_directions(0)


# ------------------------------------------------------------------------------------------------
# warps
# ------------------------------------------------------------------------------------------------
E1 = unit(0.3, 0.8, -0.5)
E2 = unit(-0.6, 0.2, 0.7)


def smooth_env(d: torch.Tensor) -> torch.Tensor:
    return 1 + 0.5 * (d @ E1) + 0.3 * (d @ E2) ** 2


def test_equirect_to_paraboloid_matches_direct_evaluation() -> None:
    env = smooth_env(E.equirect_directions(64, dtype=F64))[None, None].expand(2, 3, -1, -1)
    faces = E.equirect_to_paraboloid(env, 32, supersample=1)
    assert faces.shape == (2, 2, 3, 32, 32) and faces.dtype == F64
    uv = E.mapping._face_texel_centres(32, 1 + E.DEFAULT_MARGIN, F64, None)
    for f in (0, 1):
        direct = smooth_env(E.paraboloid_to_direction(uv, f))
        assert (faces[:, f] - direct).abs().max() < 1e-3  # measured 4.5e-4 (bilinear, 64 x 128 map)


def test_paraboloid_to_equirect_matches_direct_evaluation() -> None:
    uv = E.mapping._face_texel_centres(32, 1 + E.DEFAULT_MARGIN, F64, None)
    faces = torch.stack([smooth_env(E.paraboloid_to_direction(uv, f)) for f in (0, 1)])[None, :, None]
    back = E.paraboloid_to_equirect(faces, 32)
    assert back.shape == (1, 1, 32, 64)
    assert (back[0, 0] - smooth_env(E.equirect_directions(32, dtype=F64))).abs().max() < 1e-2  # measured 4.1e-3


def test_constant_equirect_gives_constant_faces_including_seam_and_poles() -> None:
    env = torch.full((1, 3, 16, 32), 3.0, dtype=F64)
    faces = E.equirect_to_paraboloid(env, 24, supersample=3)
    torch.testing.assert_close(faces, torch.full_like(faces, 3.0), rtol=1e-14, atol=0)


def test_equirect_longitude_wrap() -> None:
    # a map that is 1 on the first and last columns only: samples across the seam must see it
    env = torch.zeros(1, 1, 16, 32, dtype=F64)
    env[..., 0] = env[..., -1] = 1.0
    seam = torch.tensor([[[0.0, 0.0, 1.0], [0.0, 0.5, 1.0]]], dtype=F64)  # phi = ±pi
    torch.testing.assert_close(E.sample_equirect(env, seam), torch.ones(1, 1, 2, dtype=F64))


def test_warp_gradient_flows_to_equirect() -> None:
    env = torch.rand(1, 1, 4, 8, dtype=F64, generator=gen(3), requires_grad=True)
    torch.autograd.gradcheck(lambda e: E.equirect_to_paraboloid(e, 3, supersample=2), (env,))


# ------------------------------------------------------------------------------------------------
# glossy lookups
# ------------------------------------------------------------------------------------------------
EXPONENTS = [0.0, 1e-3, 1.0, 10.0, 100.0, 1e3, 1e4, 1e6, math.inf]


@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_constant_environment_gives_the_constant(dtype: torch.dtype) -> None:
    faces = torch.full((2, 2, 3, 32, 32), 1.7, dtype=dtype)
    d = torch.cat([rand_dirs(60, 4, batch=2), torch.tensor([[[1.0, 0.0, 1e-12]] * 60] * 2, dtype=F64)], 1)
    d = d.to(dtype)
    n = torch.tensor(EXPONENTS, dtype=dtype).repeat(2, 14)[:, :120]
    lookups = [functools.partial(E.glossy_lookup, kernel=k, boxes=b) for k in E.KERNELS for b in (1, 3)]
    for lookup in (*lookups, E.mipmap_glossy_lookup):
        out = lookup(faces, d, n)
        assert out.shape == (2, 3, 120) and out.dtype == dtype
        # tents read second differences of second-order tables: measured <= 4.2e-11 here (float64)
        tent = getattr(lookup, "keywords", {}).get("kernel") == "tent"
        tol = (1e-9 if tent else 1e-12) if dtype == F64 else 1e-6
        torch.testing.assert_close(out, torch.full_like(out, 1.7), rtol=tol, atol=0)


def test_brute_force_reference_against_closed_form() -> None:
    # L = 2 + ω·e: the normalised Phong lobe averages ω to R (n + 1) / (n + 2)
    env = (2 + E.equirect_directions(64, dtype=F64) @ E1)[None, None]
    d = rand_dirs(100, 5)
    for n in (10.0, 100.0, 1000.0):
        exact = 2 + (d[0] @ E1) * (n + 1) / (n + 2)
        assert (E.brute_force_glossy(env, d, n)[0, 0] - exact).abs().max() < 5e-4  # measured <= 3.3e-4
    sup = E.brute_force_glossy(env, d, 1000.0, supersample=2)[0, 0]
    assert (sup - (2 + (d[0] @ E1) * 1001 / 1002)).abs().max() < 5e-4


def test_glossy_sky_gradient_against_closed_form() -> None:
    env = (2 + E.equirect_directions(64, dtype=F64) @ E1)[None, None]
    faces = E.equirect_to_paraboloid(env, 64)
    d = rand_dirs(200, 6)
    # measured max relative errors: 0.021 / 0.0027 / 0.0035 (torchsat), 0.17 / 0.034 / 0.0033 (mip-map)
    for n, tol in ((10.0, 0.04), (100.0, 0.006), (1000.0, 0.007)):
        exact = 2 + (d[0] @ E1) * (n + 1) / (n + 2)
        out = E.glossy_lookup(faces, d, n)[0, 0]
        assert ((out - exact).abs() / exact).max() < tol


def test_glossy_bright_region_against_brute_force() -> None:
    om = E.equirect_directions(64, dtype=F64)
    env = (1 + 50 * ((om @ E1) > math.cos(0.3)).to(F64))[None, None]
    faces = E.equirect_to_paraboloid(env, 64, supersample=4)
    d = F.normalize(E1 + 0.4 * torch.randn(1, 200, 3, dtype=F64, generator=gen(7)), dim=-1)
    # measured median relative errors: 0.12 / 0.034 (torchsat) and 0.51 / 0.21 (mip-map)
    for n, tol in ((10.0, 0.2), (100.0, 0.06)):
        ref = E.brute_force_glossy(env, d, n)
        sat_err = rel_err(E.glossy_lookup(faces, d, n), ref).median()
        mip_err = rel_err(E.mipmap_glossy_lookup(faces, d, n), ref).median()
        assert sat_err < tol and sat_err < mip_err / 2


@pytest.fixture(scope="module")
def courtyard() -> tuple[torch.Tensor, torch.Tensor]:
    env = read_image(DATA / "courtyard.exr", dtype=F64)[None]
    return env, E.equirect_to_paraboloid(env, 256, supersample=2)


def test_glossy_shipped_map_against_brute_force(courtyard: tuple[torch.Tensor, torch.Tensor]) -> None:
    env, faces = courtyard
    d = rand_dirs(64, 8)
    for n, tol in ((10.0, 0.25), (100.0, 0.1), (1000.0, 0.05)):
        ref = E.brute_force_glossy(env, d, n)
        sat = E.glossy_lookup(faces, d, n)
        mip = E.mipmap_glossy_lookup(faces, d, n)
        sat_err, mip_err = rel_err(sat, ref).median(), rel_err(mip, ref).median()
        assert sat_err < tol, (n, sat_err)
        assert sat_err < mip_err, (n, sat_err, mip_err)
        assert (sat - ref).norm() < (mip - ref).norm()
        three = rel_err(E.glossy_lookup(faces, d, n, boxes=3), ref).median()
        assert three < sat_err, (n, three, sat_err)  # the 3-box mixture is closer to the Phong lobe


def lobe_mean_cos(lobe: str, alpha: float) -> float:
    """E[cos θ] under the split-sum lobe D(cos(θ / 2)) cos θ, by 1-D quadrature over θ (sin θ dθ)."""

    def weight(t: float) -> float:
        ch2, a2 = math.cos(t / 2) ** 2, alpha * alpha
        d = a2 / (ch2 * (a2 - 1) + 1) ** 2 if lobe == "ggx" else math.exp((ch2 - 1) / (ch2 * a2)) / ch2**2
        return d * math.cos(t) * math.sin(t)

    pts = [min(k * alpha, math.pi / 2) for k in (0.5, 1, 2, 4, 8)]
    num = integrate.quad(lambda t: weight(t) * math.cos(t), 0, math.pi / 2, points=pts, limit=200)[0]
    return num / integrate.quad(weight, 0, math.pi / 2, points=pts, limit=200)[0]


@pytest.mark.parametrize("lobe", ["ggx", "beckmann"])
def test_brute_force_microfacet_lobes_against_quadrature(lobe: str) -> None:
    # L = 2 + ω·e: a lobe symmetric about R averages ω to R E[cos θ]
    env = (2 + E.equirect_directions(128, dtype=F64) @ E1)[None, None]
    d = rand_dirs(50, 15)
    for alpha in (0.1, 0.2, 0.4):
        exact = 2 + (d[0] @ E1) * lobe_mean_cos(lobe, alpha)
        out = E.brute_force_glossy(env, d, lobe=lobe, roughness=alpha)[0, 0]
        assert (out - exact).abs().max() < 2e-3, (alpha, float((out - exact).abs().max()))
    const = torch.full((1, 3, 8, 16), 0.7, dtype=F64)
    out = E.brute_force_glossy(const, d, lobe=lobe, roughness=0.3)
    torch.testing.assert_close(out, torch.full((1, 3, 50), 0.7, dtype=F64))


@pytest.mark.parametrize("lobe", ["phong", "ggx", "beckmann"])
def test_tents_closer_to_brute_force_than_boxes(courtyard: tuple[torch.Tensor, torch.Tensor], lobe: str) -> None:
    env, faces = courtyard
    d = rand_dirs(48, 16)
    values = (10.0, 100.0, 1000.0) if lobe == "phong" else (0.05, 0.1, 0.2, 0.4)
    for v in values:
        kw = {"exponent": v} if lobe == "phong" else {"lobe": lobe, "roughness": v}
        ref = E.brute_force_glossy(env, d, **kw)
        tent = rel_err(E.glossy_lookup(faces, d, kernel="tent", boxes=3, **kw), ref).median()
        box = rel_err(E.glossy_lookup(faces, d, kernel="box", boxes=1, **kw), ref).median()
        assert tent < box, (v, float(tent), float(box))


def test_lobe_arguments_are_checked() -> None:
    faces, d = torch.rand(1, 2, 3, 8, 8), torch.randn(1, 4, 3)
    with pytest.raises(RuntimeError, match=r"glossy_lookup\(\): expected lobe to be one of 'phong', 'ggx', 'beckmann'"):
        E.glossy_lookup(faces, d, 10.0, lobe="blinn")
    with pytest.raises(RuntimeError, match="expected kernel to be one of 'tent', 'box', but got 'gauss'"):
        E.glossy_lookup(faces, d, 10.0, kernel="gauss")
    with pytest.raises(RuntimeError, match=r"expected roughness for lobe='ggx', but got none"):
        E.glossy_lookup(faces, d, lobe="ggx")
    with pytest.raises(RuntimeError, match=r"expected roughness for lobe='ggx', but got exponent=10.0"):
        E.glossy_lookup(faces, d, 10.0, lobe="ggx")
    with pytest.raises(RuntimeError, match=r"expected exponent for lobe='phong', but got roughness"):
        E.glossy_lookup(faces, d, 10.0, roughness=0.2)
    with pytest.raises(RuntimeError, match=r"expected exponent for lobe='phong', but got none"):
        E.glossy_lookup(faces, d)
    with pytest.raises(RuntimeError, match="expected roughness to be finite and > 0 everywhere, but got 0.0"):
        E.glossy_lookup(faces, d, lobe="beckmann", roughness=torch.tensor([0.1, 0.0, 0.2, 0.3]))
    with pytest.raises(RuntimeError, match=r"brute_force_glossy\(\): expected lobe to be one of"):
        E.brute_force_glossy(torch.rand(1, 3, 8, 16), d, 10.0, lobe="ward")


def test_roughness_gradcheck_and_continuity() -> None:
    faces = torch.rand(1, 2, 2, 8, 8, dtype=F64, generator=gen(40))
    d = rand_dirs(6, 41) * torch.tensor([1.0, 1.0, 3.0], dtype=F64)
    d = F.normalize(d, dim=-1)
    for lobe in ("ggx", "beckmann"):
        alpha = torch.tensor([[0.05, 0.1, 0.15, 0.2, 0.3, 0.45]], dtype=F64, requires_grad=True)
        fn = functools.partial(E.glossy_lookup, faces, d, lobe=lobe)
        assert torch.autograd.gradcheck(lambda a, fn=fn: fn(roughness=a), (alpha,))
        a = torch.linspace(0.05, 0.5, 200, dtype=F64).reshape(1, 200, 1)
        out = E.glossy_lookup(faces, d.unsqueeze(1).expand(1, 200, 6, 3), lobe=lobe, roughness=a)
        assert float((out[:, :, 1:] - out[:, :, :-1]).abs().max()) < 0.05 * float(out.abs().max())


def test_glossy_continuous_across_seam(courtyard: tuple[torch.Tensor, torch.Tensor]) -> None:
    _, faces = courtyard
    phi = torch.rand(50, dtype=F64, generator=gen(9)) * 2 * math.pi
    rim = torch.stack([phi.cos(), phi.sin(), torch.zeros_like(phi)], -1)[None]
    above, below = rim.clone(), rim.clone()
    above[..., 2], below[..., 2] = 1e-9, -1e-9
    for n in (3.0, 30.0, 1000.0):
        a, b = E.glossy_lookup(faces, above, n), E.glossy_lookup(faces, below, n)
        assert rel_err(a, b).max() < 1e-6


def test_float32_faces_match_float64(courtyard: tuple[torch.Tensor, torch.Tensor]) -> None:
    _, faces = courtyard
    d = rand_dirs(100, 10)
    n = torch.logspace(1, 4, 100, dtype=F64)[None]
    out64 = E.glossy_lookup(faces, d, n)
    out32 = E.glossy_lookup(faces.float(), d.float(), n.float())
    assert out32.dtype == torch.float32
    assert rel_err(out32.double(), out64).max() < 1e-3


def test_glossy_lookup_shapes_and_broadcasting() -> None:
    faces = torch.rand(2, 2, 4, 16, 16, dtype=F64, generator=gen(11))
    d = torch.randn(2, 3, 5, 3, dtype=F64, generator=gen(12))
    assert E.glossy_lookup(faces, d, 50.0).shape == (2, 4, 3, 5)
    per_pixel = torch.rand(2, 3, 5, dtype=F64, generator=gen(13)) * 100 + 1
    out = E.glossy_lookup(faces, d, per_pixel)
    for i in range(2):  # batch entries are independent
        torch.testing.assert_close(
            out[i : i + 1], E.glossy_lookup(faces[i : i + 1], d[i : i + 1], per_pixel[i : i + 1])
        )
    torch.testing.assert_close(E.glossy_lookup(faces, 2.5 * d, per_pixel), out)  # directions need not be unit


def test_roughness_to_exponent() -> None:
    a = torch.tensor([0.01, 0.1, 0.3, 1.0, 2.0], dtype=F64)
    torch.testing.assert_close(E.roughness_to_exponent(a), (0.5 / a**2 - 0.5).clamp(min=0))
    ggx = E.roughness_to_exponent(a, "ggx")
    scale = math.sqrt((-math.log(0.1) - 0.9) / 0.9)
    torch.testing.assert_close(ggx, E.roughness_to_exponent(a * scale))
    assert (E.roughness_to_exponent(a[:3], "ggx", cutoff=0.5) > ggx[:3]).all()  # a smaller cutoff: narrower
    assert (ggx.diff() <= 0).all()
    with pytest.raises(RuntimeError, match=r"roughness_to_exponent\(\): expected roughness to be > 0 everywhere"):
        E.roughness_to_exponent(torch.tensor([0.1, 0.0]))
    with pytest.raises(RuntimeError, match="expected model to be one of 'beckmann', 'ggx', but got 'phong'"):
        E.roughness_to_exponent(0.1, "phong")
    with pytest.raises(RuntimeError, match=r"expected cutoff to be a number in \(0, 1\), but got 1.0"):
        E.roughness_to_exponent(0.1, "ggx", cutoff=1.0)


def test_reflect() -> None:
    v = torch.randn(100, 3, dtype=F64, generator=gen(14))
    nrm = torch.randn(100, 3, dtype=F64, generator=gen(15)) * 2
    r = E.reflect(v, nrm)
    vn, nn = F.normalize(v, dim=-1), F.normalize(nrm, dim=-1)
    torch.testing.assert_close(r.norm(dim=-1), torch.ones(100, dtype=F64))
    torch.testing.assert_close((r * nn).sum(-1), -(vn * nn).sum(-1))
    torch.testing.assert_close(torch.linalg.cross(r, nn), torch.linalg.cross(vn, nn))  # same plane, mirrored


def test_render_glossy_and_module_twins() -> None:
    faces = torch.rand(1, 2, 3, 16, 16, dtype=F64, generator=gen(16))
    normals = torch.randn(1, 4, 5, 3, dtype=F64, generator=gen(17))
    view = torch.tensor([0.0, 0.0, -1.0], dtype=F64)
    n = torch.rand(1, 4, 5, dtype=F64, generator=gen(18)) * 200
    img = E.render_glossy(faces, normals, view, n)
    assert img.shape == (1, 3, 4, 5)
    torch.testing.assert_close(img, E.glossy_lookup(faces, E.reflect(view.expand(1, 4, 5, 3), normals), n))
    renderer = E.GlossyRenderer()
    assert repr(renderer) == "GlossyRenderer(margin=0.25, roughness_model=None, cutoff=0.9, boxes=1)"
    torch.testing.assert_close(renderer(faces, normals, view, n), img)
    rough = E.GlossyRenderer(roughness_model="ggx", cutoff=0.8)
    alpha = torch.rand(1, 4, 5, dtype=F64, generator=gen(19)) * 0.5 + 0.01
    expect = E.render_glossy(faces, normals, view, E.roughness_to_exponent(alpha, "ggx", cutoff=0.8))
    torch.testing.assert_close(rough(faces, normals, view, alpha), expect)
    warp = E.EquirectToParaboloid(8, margin=0.5, supersample=1)
    assert repr(warp) == "EquirectToParaboloid(size=8, margin=0.5, supersample=1)"
    env = torch.rand(1, 3, 8, 16, dtype=F64, generator=gen(20))
    torch.testing.assert_close(warp(env), E.equirect_to_paraboloid(env, 8, margin=0.5, supersample=1))
    with pytest.raises(RuntimeError, match=r"GlossyRenderer\(\): expected roughness_model to be one of None, 'beck"):
        E.GlossyRenderer(roughness_model="phong")
    three = E.GlossyRenderer(boxes=3)
    torch.testing.assert_close(three(faces, normals, view, n), E.render_glossy(faces, normals, view, n, boxes=3))
    with pytest.raises(RuntimeError, match=r"GlossyRenderer\(\): expected boxes to be one of 1, 2, 3, but got 4"):
        E.GlossyRenderer(boxes=4)


def _safe_dirs(p: int, seed: int) -> torch.Tensor:
    # directions away from the seam band and with boxes away from the face edges
    d = torch.randn(1, p, 3, dtype=F64, generator=gen(seed))
    d[..., 2] = d[..., 2].sign() * (d[..., 2].abs() + 1.5)
    return F.normalize(d, dim=-1)


def test_gradcheck_faces_exponent_directions() -> None:
    faces = torch.rand(1, 2, 2, 6, 6, dtype=F64, generator=gen(21)).requires_grad_()
    d = _safe_dirs(4, 22).requires_grad_()
    n = (torch.rand(1, 4, dtype=F64, generator=gen(23)) * 30 + 5).requires_grad_()
    torch.autograd.gradcheck(lambda f, d, n: E.glossy_lookup(f, d, n), (faces, d, n))


def test_gradcheck_box_mixture() -> None:
    faces = torch.rand(1, 2, 1, 6, 6, dtype=F64, generator=gen(28)).requires_grad_()
    d = _safe_dirs(3, 29).requires_grad_()
    n = (torch.rand(1, 3, dtype=F64, generator=gen(30)) * 30 + 5).requires_grad_()
    torch.autograd.gradcheck(lambda f, d, n: E.glossy_lookup(f, d, n, boxes=3), (faces, d, n))


def test_gradcheck_in_seam_band() -> None:
    faces = torch.rand(1, 2, 1, 6, 6, dtype=F64, generator=gen(24)).requires_grad_()
    d = torch.randn(1, 3, 3, dtype=F64, generator=gen(25))
    d[..., 2] = torch.tensor([0.05, -0.1, 0.12], dtype=F64)
    d = d.requires_grad_()
    torch.autograd.gradcheck(lambda f, d: E.glossy_lookup(f, d, 40.0), (faces, d))


def test_gradcheck_render_normals_and_mipmap() -> None:
    faces = torch.rand(1, 2, 1, 4, 4, dtype=F64, generator=gen(26)).requires_grad_()
    view = torch.tensor([0.0, 0.0, -1.0], dtype=F64)
    normals = F.normalize(torch.tensor([[[[0.3, 0.2, 1.0], [-0.2, 0.1, 0.8]]]], dtype=F64), dim=-1).requires_grad_()
    torch.autograd.gradcheck(lambda f, nrm: E.render_glossy(f, nrm, view, 20.0), (faces, normals))
    d = _safe_dirs(3, 27)
    torch.autograd.gradcheck(lambda f: E.mipmap_glossy_lookup(f, d, 20.0), (faces,))


def test_prefiltered_levels_against_closed_form() -> None:
    # L = 2 + ω·e on the faces: every prefiltered texel at direction R is 2 + (R·e) (n + 1) / (n + 2)
    size, extent = 64, 1.25
    uv = E.mapping._face_texel_centres(size, extent, F64, None)
    om = torch.stack([E.paraboloid_to_direction(uv, 0), E.paraboloid_to_direction(uv, 1)])  # (2, S, S, 3)
    faces = (2 + om @ E1)[None, :, None]
    pre = E.prefilter_glossy(faces, (10.0, 100.0))
    # measured max relative errors 5.8e-4 (n = 10) and 2.2e-3 (n = 100): texel-centre sampling
    for lv, n in zip(pre.levels, pre.exponents):
        s = lv.shape[-1]
        tuv = E.mapping._face_texel_centres(s, extent, F64, None)
        r = torch.stack([E.paraboloid_to_direction(tuv, 0), E.paraboloid_to_direction(tuv, 1)])
        exact = 2 + (r @ E1) * (n + 1) / (n + 2)
        assert ((lv[0, :, 0] - exact).abs() / exact).max() < 5e-3


def test_prefiltered_lookup_interpolates_levels_continuously() -> None:
    faces = torch.rand(1, 2, 3, 32, 32, dtype=F64, generator=gen(40))
    pre = E.prefilter_glossy(faces, (4.0, 64.0), max_size=16)
    d = _safe_dirs(20, 41)
    at = E.prefiltered_glossy_lookup(pre, d, 64.0)
    assert torch.allclose(E.prefiltered_glossy_lookup(pre, d, 1e6), at)  # beyond the last level: clamped
    lo, hi = E.prefiltered_glossy_lookup(pre, d, 16.0 - 1e-9), E.prefiltered_glossy_lookup(pre, d, 16.0 + 1e-9)
    assert (lo - hi).abs().max() < 1e-8  # no jump between levels
    mid = E.prefiltered_glossy_lookup(pre, d, math.exp(0.5 * (math.log(6.0) + math.log(66.0))) - 2)
    both = 0.5 * (E.prefiltered_glossy_lookup(pre, d, 4.0) + at)
    assert torch.allclose(mid, both)  # halfway in log(n + 2): the mean of the two levels


def test_prefiltered_gradcheck_and_errors() -> None:
    faces = torch.rand(1, 2, 1, 8, 8, dtype=F64, generator=gen(42)).requires_grad_()
    d = _safe_dirs(3, 43)
    n = torch.tensor([[5.0, 20.0, 40.0]], dtype=F64, requires_grad=True)
    torch.autograd.gradcheck(
        lambda f, e: E.prefiltered_glossy_lookup(E.prefilter_glossy(f, (4.0, 64.0)), d, e), (faces, n)
    )
    with pytest.raises(RuntimeError, match=r"prefilter_glossy\(\): expected exponents to be finite, >= 0 and incr"):
        E.prefilter_glossy(faces.detach(), (64.0, 4.0))
    with pytest.raises(TypeError, match=r"prefiltered_glossy_lookup\(\): expected prefiltered to be what"):
        E.prefiltered_glossy_lookup(faces, d, 10.0)


@pytest.mark.parametrize(("margin", "boxes"), [(0.25, 1), (0.25, 3), (0.0, 1)])
def test_compile_path_equals_eager_path(margin: float, boxes: int) -> None:
    # Under torch.compile every direction is also looked up in the other face (weight 0 outside
    # the seam band) instead of gathering the band: values and gradients must not change.
    faces = torch.rand(2, 2, 3, 8, 8, dtype=F64, generator=gen(40)).requires_grad_()
    d = torch.randn(2, 60, 3, dtype=F64, generator=gen(41))
    d[0, :25, 2] *= 0.05  # many lookups in the band in batch 0, few in batch 1
    d[:, 25:30, 2] = 0.0  # on the seam
    d = d.requires_grad_()
    n = torch.logspace(-1, 4, 60, dtype=F64).expand(2, 60).clone().requires_grad_()
    weight = torch.rand(2, 3, 60, dtype=F64, generator=gen(42))
    results = []
    for both in (False, True):
        out = E.lookup._glossy_lookup(faces, d, n, margin, boxes, both_faces=both)
        results.append((out, torch.autograd.grad((out * weight).sum(), (faces, d, n))))
    (out0, grads0), (out1, grads1) = results
    torch.testing.assert_close(out1, out0, rtol=0, atol=0)
    for g1, g0 in zip(grads1, grads0, strict=True):
        assert torch.isfinite(g1).all()
        torch.testing.assert_close(g1, g0, rtol=1e-12, atol=1e-12)
    eager = E.glossy_lookup(faces, d, n, margin=margin, boxes=boxes, kernel="box")
    torch.testing.assert_close(eager, out0, rtol=0, atol=0)


def test_glossy_renderer_traces_fullgraph() -> None:
    # Dynamo alone (backend "eager"): the graph must have no break; torch.compile with inductor
    # is covered by tests/test_nn.py.
    torch._dynamo.reset()
    faces = torch.rand(2, 2, 3, 8, 8, generator=gen(43))
    normals = torch.randn(2, 5, 6, 3, generator=gen(44))
    normals[0, :2, :, 2] *= 0.05  # reflections near the seam
    view = torch.tensor([0.0, 0.0, -1.0])
    roughness = 0.05 + 0.5 * torch.rand(2, 5, 6, generator=gen(45))
    for boxes in (1, 3):
        renderer = E.GlossyRenderer(roughness_model="ggx", boxes=boxes)
        compiled = torch.compile(renderer, fullgraph=True, backend="eager")
        torch.testing.assert_close(
            compiled(faces, normals, view, roughness), renderer(faces, normals, view, roughness), rtol=1e-6, atol=1e-6
        )


def test_lobe_half_angle_validates_like_glossy_lookup() -> None:
    torch.testing.assert_close(E.lobe_half_angle(298), torch.tensor(0.1))
    assert E.lobe_half_angle(torch.tensor(1.0, dtype=F64)).dtype == F64
    with pytest.raises(RuntimeError, match=r"lobe_half_angle\(\): expected exponent to be >= 0 .* but got -1.0"):
        E.lobe_half_angle(-1.0)
    with pytest.raises(RuntimeError, match=r"expected exponent to be >= 0 and not NaN everywhere, but got nan"):
        E.lobe_half_angle(torch.tensor([1.0, math.nan]))
    with pytest.raises(TypeError, match=r"expected exponent to be a number or a tensor, but got str '1'"):
        E.lobe_half_angle("1")


def test_input_validation() -> None:
    faces = torch.rand(1, 2, 3, 8, 8)
    d = torch.randn(1, 4, 3)
    with pytest.raises(RuntimeError, match=r"expected faces of shape \(N, 2, C, S, S\), but got \[1, 3, 3, 8, 8\]"):
        E.glossy_lookup(torch.rand(1, 3, 3, 8, 8), d, 10.0)
    with pytest.raises(RuntimeError, match="expected faces to be a floating tensor, but got torch.int64"):
        E.glossy_lookup(torch.ones(1, 2, 3, 8, 8, dtype=torch.int64), d, 10.0)
    with pytest.raises(RuntimeError, match=r"expected directions of shape \(N, \.\.\., 3\), but got \[1, 4, 2\]"):
        E.glossy_lookup(faces, torch.randn(1, 4, 2), 10.0)
    with pytest.raises(RuntimeError, match="with N = 1"):
        E.glossy_lookup(faces, torch.randn(2, 4, 3), 10.0)
    with pytest.raises(RuntimeError, match="expected exponent broadcastable to the direction shape"):
        E.glossy_lookup(faces, d, torch.ones(5))
    with pytest.raises(RuntimeError, match="expected exponent to be >= 0 and not NaN"):
        E.glossy_lookup(faces, d, torch.tensor([[1.0, -1.0, 2.0, 3.0]]))
    with pytest.raises(RuntimeError, match="expected exponent to be >= 0 and not NaN"):
        E.glossy_lookup(faces, d, math.nan)
    with pytest.raises(RuntimeError, match=r"expected boxes to be None or one of 1, 2, 3, but got 0"):
        E.glossy_lookup(faces, d, 10.0, boxes=0)
    with pytest.raises(RuntimeError, match="expected margin to be a finite number >= 0"):
        E.glossy_lookup(faces, d, 10.0, margin=-0.1)
    with pytest.raises(RuntimeError, match=r"expected faces of a power-of-two size S, but got S = 6"):
        E.mipmap_glossy_lookup(torch.rand(1, 2, 3, 6, 6), d, 10.0)
    with pytest.raises(RuntimeError, match=r"expected equirect of shape \(N, C, H, 2H\)"):
        E.equirect_to_paraboloid(torch.rand(1, 3, 8, 8), 4)
    with pytest.raises(RuntimeError, match="expected supersample to be a positive integer"):
        E.equirect_to_paraboloid(torch.rand(1, 3, 8, 16), 4, supersample=0)
    with pytest.raises(RuntimeError, match=r"expected face to be 0 .* everywhere, but got 2"):
        E.paraboloid_to_direction(torch.zeros(2, 2), torch.tensor([0, 2]))
    with pytest.raises(RuntimeError, match=r"render_glossy\(\): expected normals of shape \(N, H, W, 3\)"):
        E.render_glossy(faces, torch.randn(4, 3), torch.randn(3), 10.0)
    with pytest.raises(RuntimeError, match=r"expected directions on the device of faces \(cpu\), but got meta"):
        E.glossy_lookup(faces, d.to("meta"), 10.0)
    with pytest.raises(RuntimeError, match=r"expected directions to be finite, but it contains NaN or Inf \(in 1 of"):
        E.glossy_lookup(faces, torch.tensor([[[0.0, math.nan, 1.0]]]), 10.0)
    with pytest.raises(TypeError, match=r"expected exponent to be a number or a tensor, but got str"):
        E.glossy_lookup(faces, d, "10")
    with pytest.raises(RuntimeError, match=r"expected view and normal of broadcastable shapes, but got \[5, 3\]"):
        E.reflect(torch.randn(5, 3), torch.randn(4, 3))
    with pytest.raises(RuntimeError, match=r"view_dirs broadcastable .* \[1, 4, 4, 3\], but got shape \[2, 3\]"):
        E.render_glossy(faces, torch.randn(1, 4, 4, 3), torch.randn(2, 3), 10.0)


# ------------------------------------------------------------------------------------------------
# io
# ------------------------------------------------------------------------------------------------
def test_shipped_maps_and_attribution() -> None:
    for name in ("studio.exr", "courtyard.exr"):
        env = read_image(DATA / name)
        assert env.shape == (3, 512, 1024) and env.dtype == torch.float32
        assert torch.isfinite(env).all() and env.min() > -1e-3 and env.max() > 10  # DWAB: tiny negatives
    assert "CC0" in (DATA / "README.md").read_text()


def test_io_round_trips(tmp_path) -> None:  # noqa: ANN001
    img = torch.rand(3, 5, 7, generator=gen(30)) * 100
    assert torch.equal(read_image(write_image(tmp_path / "a.exr", img, dtype=torch.float32)), img)
    half = read_image(write_image(tmp_path / "h.exr", img))
    torch.testing.assert_close(half, img.half().float())
    rgbe = read_image(write_image(tmp_path / "b.hdr", img))
    # RGBE: 8 mantissa bits under an exponent shared by the three channels of a pixel
    assert ((rgbe - img).abs() / img.amax(0, keepdim=True)).max() < 1e-2
    png = read_image(write_image(tmp_path / "c.png", img / 100, exposure=1.0, operator="aces"))
    expect = srgb_decode(torch.round(tonemap(img / 100, exposure=1.0, operator="aces") * 255) / 255)
    torch.testing.assert_close(png, expect, rtol=0, atol=1e-6)
    gray = read_image(write_image(tmp_path / "g.png", img[:1] / 100, operator="clamp"))
    assert gray.shape == (1, 5, 7)


def test_tonemap_and_srgb() -> None:
    x = torch.logspace(-4, 4, 200, dtype=F64)
    for op in ("reinhard", "aces", "clamp"):
        y = tonemap(x, operator=op)
        assert (y >= 0).all() and (y <= 1).all() and (y.diff() >= 0).all()
    torch.testing.assert_close(srgb_decode(srgb_encode(x.clamp(max=1))), x.clamp(max=1))
    assert np.isclose(float(tonemap(torch.tensor(1.0), exposure=-1.0, operator="clamp")), 0.7353569)


def test_io_errors(tmp_path) -> None:  # noqa: ANN001
    with pytest.raises(FileNotFoundError, match="no such image file"):
        read_image(tmp_path / "missing.exr")
    shape = r"write_image\(\): expected image of shape \(C, H, W\) with C = 1, 3 or 4, but got "
    with pytest.raises(RuntimeError, match=shape + r"\[4, 4\]"):
        write_image(tmp_path / "x.png", torch.rand(4, 4))
    with pytest.raises(RuntimeError, match=shape + r"\[2, 4, 4\]"):
        write_image(tmp_path / "x.png", torch.rand(2, 4, 4))
    with pytest.raises(RuntimeError, match=r"write_image\(\): expected image to be floating, but got torch.uint8"):
        write_image(tmp_path / "x.png", torch.zeros(3, 4, 4, dtype=torch.uint8))
    with pytest.raises(TypeError, match=r"write_image\(\): expected image to be a tensor, but got ndarray"):
        write_image(tmp_path / "x.png", np.zeros((3, 4, 4)))
    dtypes = r"write_image\(\): expected dtype to be one of torch.float16, torch.float32, but got torch.float64"
    with pytest.raises(RuntimeError, match=dtypes):
        write_image(tmp_path / "x.exr", torch.rand(3, 4, 4), dtype=torch.float64)
    with pytest.raises(RuntimeError, match=r"tonemap\(\): expected operator to be one of .*, but got 'filmic'"):
        tonemap(torch.rand(3), operator="filmic")


def test_io_without_openimageio_names_the_extra():
    # A fresh interpreter in which OpenImageIO cannot be imported.
    code = (
        "import sys; sys.modules['OpenImageIO'] = None\n"
        "try:\n    import torchsat.io\nexcept ImportError as e:\n    print(e)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert "pip install 'torchsat[io]'" in out
