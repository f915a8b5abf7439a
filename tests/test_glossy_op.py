"""Tests for the fused CPU glossy lookups (torch.ops.torchsat._glossy_lookup, _glossy_tent_lookup, backwards).

The reference is ``envmap.lookup._glossy_lookup_composite``: the same arithmetic as tensor ops over the
float64 tables (itself tested against brute force in test_envmap.py). The tents' second-order tables
are summed in another order there: the two agree to about 1e-9 of the values (more near the seam
band's edge, where a tent of the other face barely overlaps it and gets a weight near 0).
"""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from _util import capture_calls

from torchsat import envmap as E

F64 = torch.float64
OP = torch.ops.torchsat._glossy_lookup
BWD = torch.ops.torchsat._glossy_lookup_backward
TOP = torch.ops.torchsat._glossy_tent_lookup
TBWD = torch.ops.torchsat._glossy_tent_lookup_backward
OPS = {"box": (OP, BWD), "tent": (TOP, TBWD)}
# value and gradient tolerances (rtol = atol) against the composite, per kernel
TOL = {"box": (1e-11, 1e-9), "tent": (1e-7, 1e-5)}


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def inputs(
    n: int, c: int, s: int, p: int, seed: int, dtype: torch.dtype = F64, band: float = 0.3, special: bool = True
):
    """Faces, directions (a third of them near the seam) and exponents from 1 to 1e4.

    With ``special``, also the poles, a direction exactly on the seam and exponent 0.
    """
    g = gen(seed)
    faces = torch.rand(n, 2, c, s, s, dtype=dtype, generator=g) * 4
    d = torch.randn(n, p, 3, dtype=dtype, generator=g)
    d[:, : p // 3, 2] *= band  # near the seam: both faces are read
    expo = torch.exp(torch.rand(n, p, dtype=dtype, generator=g) * 9.2)  # 1 .. 1e4
    if not special:
        return faces, d, expo
    d[:, 0] = torch.tensor([0.0, 0.0, 1.0], dtype=dtype)  # the poles and the seam exactly
    if p > 2:
        d[:, 1] = torch.tensor([0.0, 0.0, -1.0], dtype=dtype)
        d[:, 2] = torch.tensor([1.0, 0.0, 0.0], dtype=dtype)
    expo[:, -1] = 0.0
    return faces, d, expo


def op_args(s: int, margin: float, boxes: int, kernel: str = "box", lobe: str = "phong") -> tuple:
    extent = 1 + margin
    widths, weights = E.KERNEL_FITS[(lobe, kernel, boxes)]
    sa = E.lookup._solid_angle(s, extent)
    scalars = (
        extent, E.seam_band(margin), E.MIN_BOX_TEXELS, E.MAX_HALF_ANGLE, E._common._MIN_DEN, list(widths), list(weights)
    )
    return sa, scalars


@pytest.mark.parametrize("kernel", ["box", "tent"])
@pytest.mark.parametrize("boxes", [1, 2, 3])
@pytest.mark.parametrize("margin", [0.25, 0.0, 0.6])
@pytest.mark.parametrize("c", [1, 3, 4, 9])  # C + 1 = 2, 4 (one group of 4), 5 (one of 8), 10 (two of 8)
def test_fused_matches_composite(kernel: str, boxes: int, margin: float, c: int) -> None:
    faces, d, n = inputs(2, c, 12, 150, seed=c * 10 + boxes)
    ref = E.lookup._glossy_lookup_composite(faces, d, n, margin, boxes, both_faces=False, kernel=kernel)
    got = E.lookup._glossy_lookup(faces, d, n, margin, boxes, both_faces=False, kernel=kernel)
    tol = TOL[kernel][0]
    torch.testing.assert_close(got, ref, rtol=tol, atol=tol)


@pytest.mark.parametrize("lobe", ["ggx", "beckmann"])
def test_fused_matches_composite_microfacet_lobes(lobe: str) -> None:
    faces, d, n = inputs(1, 3, 16, 200, seed=31)
    for kernel in ("box", "tent"):
        ref = E.lookup._glossy_lookup_composite(faces, d, n, 0.25, 3, False, kernel=kernel, lobe=lobe)
        got = E.lookup._glossy_lookup(faces, d, n, 0.25, 3, False, kernel=kernel, lobe=lobe)
        torch.testing.assert_close(got, ref, rtol=TOL[kernel][0], atol=TOL[kernel][0])


@pytest.mark.parametrize("kernel", ["box", "tent"])
@pytest.mark.parametrize("boxes", [1, 3])
@pytest.mark.parametrize("c", [3, 9])
def test_fused_gradients_match_composite(kernel: str, boxes: int, c: int) -> None:
    faces, d, n = inputs(1, c, 10, 90, seed=7 + c)
    leaves = [t.clone().requires_grad_() for t in (faces, d, n)]
    g = torch.randn(1, c, 90, dtype=F64, generator=gen(3))
    grads = []
    for fn in (E.lookup._glossy_lookup, E.lookup._glossy_lookup_composite):
        out = fn(*leaves, 0.25, boxes, both_faces=False, kernel=kernel)
        grads.append(torch.autograd.grad(out, leaves, g))
    tol = TOL[kernel][1]
    for got, ref in zip(*grads):
        torch.testing.assert_close(got, ref, rtol=tol, atol=tol * float(ref.abs().max()))


@pytest.mark.parametrize("kernel", ["box", "tent"])
@pytest.mark.parametrize("face_dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("dir_dtype", [torch.float32, torch.float64])
def test_dtypes(kernel: str, face_dtype: torch.dtype, dir_dtype: torch.dtype) -> None:
    faces, d, n = inputs(1, 3, 16, 200, seed=11)
    ref = E.lookup._glossy_lookup_composite(faces, d, n, 0.25, 1, both_faces=False, kernel=kernel)
    out = E.glossy_lookup(faces.to(face_dtype), d.to(dir_dtype), n.to(dir_dtype), kernel=kernel)
    assert out.dtype == face_dtype
    # float32 inputs: the rounding of the inputs moves the boxes a little
    tol = max(1e-10, TOL[kernel][0]) if face_dtype == dir_dtype == F64 else 1e-4
    torch.testing.assert_close(out.to(F64), ref, rtol=tol, atol=tol)


@pytest.mark.parametrize("kernel", ["box", "tent"])
def test_gradcheck(kernel: str) -> None:
    faces, d, n = inputs(1, 2, 5, 12, seed=5, band=0.15, special=False)
    n = n.clamp(max=300.0)  # the box edges move by more than gradcheck's step at every exponent
    sa, scalars = op_args(5, 0.25, 2, kernel)
    op = OPS[kernel][0]

    def f(faces, d, n):  # noqa: ANN001, ANN202
        return op(faces, sa, d, n, *scalars)[0]

    leaves = [t.clone().requires_grad_() for t in (faces, d, n)]
    assert torch.autograd.gradcheck(f, leaves)


def exponent_sweep(kernel: str) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Lookups and d/d(log n) of 64 directions at 400 exponents 10 .. 1e4 (steps of 0.0075 in log10 n)."""
    faces, d, _ = inputs(1, 3, 32, 64, seed=17, special=False)
    n = torch.logspace(1, 4, 400, dtype=F64).reshape(1, 400, 1).requires_grad_()
    dd = d.unsqueeze(1).expand(1, 400, 64, 3)
    out = E.glossy_lookup(faces, dd, n, kernel=kernel)
    (g,) = torch.autograd.grad(out.sum(), n)
    return out.detach(), (g * n).detach().flatten(), n.detach()


def test_tent_lookups_continuous_in_the_exponent() -> None:
    out, slope, n = exponent_sweep("tent")
    # values: consecutive exponents (0.0075 apart in log10) change the result by little
    step = (out[:, :, 1:] - out[:, :, :-1]).abs().amax()
    assert float(step) < 0.05 * float(out.abs().amax())
    # the gradient is exact: it matches a one-sided difference in log n at every exponent (where
    # a tap crosses a table node within the step, the other side's slope differs a little; the
    # step is large enough for the lookups' rounding, ~1e-9 of the value at n = 1e4)
    faces, d, _ = inputs(1, 3, 32, 64, seed=17, special=False)
    dd = d.unsqueeze(1).expand(1, 400, 64, 3)
    with torch.no_grad():
        h = 1e-5
        mid, up, down = (E.glossy_lookup(faces, dd, n * math.exp(s), kernel="tent").sum((0, 1, 3)) for s in (0, h, -h))
    tol = 1e-3 * float(slope.abs().max())
    near = torch.minimum(((up - mid) / h - slope).abs(), ((mid - down) / h - slope).abs())
    assert float(near.max()) < tol


@pytest.mark.parametrize("kernel", ["box", "tent"])
def test_opcheck(kernel: str) -> None:
    OP, BWD = OPS[kernel]  # noqa: N806
    faces, d, n = inputs(1, 3, 6, 20, seed=9)
    sa, scalars = op_args(6, 0.25, 1, kernel)
    for mask in ([True, False, False], [False, True, True], [True, True, True]):
        leaves = [t.clone().requires_grad_(m) for t, m in zip((faces, d, n), mask)]
        torch.library.opcheck(OP.default, (leaves[0], sa, leaves[1], leaves[2], *scalars))
    out, table = OP(faces, sa, d, n, *scalars)
    g = torch.randn_like(out)
    torch.library.opcheck(BWD.default, (g, faces, table, sa, d, n, *scalars, None, [True, True, True]))
    view = torch.tensor([[[0.1, -0.2, -1.0]]], dtype=F64)
    torch.library.opcheck(OP.default, (faces.clone().requires_grad_(), sa, d, n, *scalars, view))
    out, table = OP(faces, sa, d, n, *scalars, view)
    torch.library.opcheck(BWD.default, (g, faces, table, sa, d, n, *scalars, view, [True, True, True]))


@pytest.mark.parametrize("kernel", ["box", "tent"])
def test_backward_calls_the_registered_op_and_double_backward_is_refused(kernel: str) -> None:
    BWD = OPS[kernel][1]  # noqa: N806
    faces, d, n = inputs(1, 3, 6, 20, seed=2)
    faces.requires_grad_()
    out = E.glossy_lookup(faces, d, n, kernel=kernel)
    calls = capture_calls(BWD.default, lambda: torch.autograd.grad(out.sum(), faces, create_graph=True))
    assert calls
    g = torch.autograd.grad(E.glossy_lookup(faces, d, n, kernel=kernel).sum(), faces, create_graph=True)[0]
    with pytest.raises(NotImplementedError, match="double backward"):
        g.sum().backward()


def test_deterministic_gradients() -> None:
    faces, d, n = inputs(1, 3, 32, 20000, seed=4)
    leaves = [t.clone().requires_grad_() for t in (faces, d, n)]
    g = torch.randn(1, 3, 20000, dtype=F64, generator=gen(1))
    first = torch.autograd.grad(E.glossy_lookup(*leaves), leaves, g)
    for _ in range(2):
        again = torch.autograd.grad(E.glossy_lookup(*leaves), leaves, g)
        for a, b in zip(first, again):
            assert torch.equal(a, b)


@pytest.mark.parametrize("kernel", ["box", "tent"])
def test_simd_levels_agree(simd_level: str, kernel: str) -> None:
    faces, d, n = inputs(1, 3, 16, 500, seed=6)
    leaves = [t.clone().requires_grad_() for t in (faces, d, n)]
    out = E.glossy_lookup(*leaves, boxes=3, kernel=kernel)
    grads = torch.autograd.grad(out.sum(), leaves)
    ref = E.lookup._glossy_lookup_composite(faces, d, n, 0.25, 3, both_faces=False, kernel=kernel)
    tol, gtol = TOL[kernel]
    torch.testing.assert_close(out, ref, rtol=tol, atol=tol)
    leaves = [t.clone().requires_grad_() for t in (faces, d, n)]
    ref_out = E.lookup._glossy_lookup_composite(*leaves, 0.25, 3, False, kernel=kernel)
    ref_grads = torch.autograd.grad(ref_out.sum(), leaves)
    for a, b in zip(grads, ref_grads):
        torch.testing.assert_close(a, b, rtol=gtol, atol=gtol * float(b.abs().max()))


def test_nan_inputs_give_nan_not_a_crash() -> None:
    faces, d, n = inputs(1, 3, 8, 6, seed=1)
    sa, scalars = op_args(8, 0.25, 1)
    d[0, 0] = float("nan")
    n[0, 1] = float("nan")
    out = OP(faces, sa, d, n, *scalars)[0]
    assert out[0, :, :2].isnan().all()
    assert out[0, :, 2:].isfinite().all()


@pytest.mark.parametrize("kernel", ["box", "tent"])
def test_empty_and_tiny(kernel: str) -> None:
    faces, d, n = inputs(1, 3, 1, 5, seed=3)  # a 1x1 face
    out = E.glossy_lookup(faces, d, n, kernel=kernel)
    ref = E.lookup._glossy_lookup_composite(faces, d, n, 0.25, 1, both_faces=False, kernel=kernel)
    torch.testing.assert_close(out, ref, rtol=1e-11, atol=1e-11)
    faces = faces.requires_grad_()
    out = E.glossy_lookup(faces, d[:, :0], n[:, :0], kernel=kernel)
    assert out.shape == (1, 3, 0)
    (g,) = torch.autograd.grad(out.sum(), faces)
    assert torch.equal(g, torch.zeros_like(faces))


def test_errors_name_the_argument() -> None:
    faces, d, n = inputs(1, 3, 8, 6, seed=1)
    sa, scalars = op_args(8, 0.25, 1)
    cases = [
        ((faces[:, :1], sa, d, n), "faces of shape"),
        ((faces, sa[:4], d, n), "solid_angle of shape"),
        ((faces, sa, d[..., :2], n), "directions of shape"),
        ((faces, sa, d, n.float()), "exponent of dtype"),
        ((faces, sa, d, n[:, :3]), "exponent of shape"),
        ((faces.int(), sa, d, n), "faces of dtype"),
    ]
    for args, msg in cases:
        with pytest.raises(RuntimeError, match=msg):
            OP(*args, *scalars)
        with pytest.raises(RuntimeError, match=msg):  # the fake kernel words it alike
            OP(*(a.to("meta") for a in args), *scalars)
    with pytest.raises(RuntimeError, match="seam_band"):
        OP(faces, sa, d, n, 1.25, 1.5, *scalars[2:])


def test_compile_matches_eager() -> None:
    faces, d, n = inputs(1, 3, 16, 64, seed=8)
    normals = F.normalize(d, dim=-1).reshape(1, 8, 8, 3)
    view = torch.tensor([0.0, 0.0, -1.0], dtype=F64)
    n = n.reshape(1, 8, 8)

    def render(faces, normals, n):  # noqa: ANN001, ANN202
        return E.render_glossy(faces, normals, view, n)

    torch._dynamo.reset()
    compiled = torch.compile(render, fullgraph=True, backend="aot_eager")
    torch.testing.assert_close(compiled(faces, normals, n), render(faces, normals, n), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("view_shape", [(3,), (2, 1, 1, 3), (2, 5, 6, 3)])
@pytest.mark.parametrize("boxes", [1, 3])
def test_render_reflects_inside_the_operator(view_shape: tuple, boxes: int) -> None:
    g = gen(21)
    faces = torch.rand(2, 2, 3, 12, 12, dtype=F64, generator=g) * 3
    normals = torch.randn(2, 5, 6, 3, dtype=F64, generator=g)
    view = torch.randn(view_shape, dtype=F64, generator=g) + torch.tensor([0.0, 0.0, -2.0], dtype=F64)
    expo = torch.exp(torch.rand(2, 5, 6, dtype=F64, generator=g) * 9)
    leaves = [t.clone().requires_grad_() for t in (faces, normals, expo)]
    out = E.render_glossy(leaves[0], leaves[1], view, leaves[2], boxes=boxes)
    r = E.reflect(view, leaves[1])
    kernel = E.DEFAULT_KERNEL
    ref = E.lookup._glossy_lookup_composite(leaves[0], r, leaves[2], E.DEFAULT_MARGIN, boxes, False, kernel=kernel)
    tol, gtol = TOL[kernel]
    torch.testing.assert_close(out, ref, rtol=max(tol, 1e-10), atol=max(tol, 1e-10))
    w = torch.randn_like(out)
    for got, want in zip(torch.autograd.grad(out, leaves, w), torch.autograd.grad(ref, leaves, w)):
        torch.testing.assert_close(got, want, rtol=gtol, atol=gtol * float(want.abs().max()))
    # a view that needs a gradient goes through envmap.reflect
    v = view.clone().requires_grad_()
    out = E.render_glossy(faces, normals, v, expo, boxes=boxes)
    (gv,) = torch.autograd.grad(out.sum(), v)
    assert gv.shape == view.shape and gv.abs().sum() > 0


def test_view_gradcheck_through_the_operator_and_errors() -> None:
    faces, d, n = inputs(1, 2, 5, 12, seed=13, special=False)
    n = n.clamp(max=300.0)
    sa, scalars = op_args(5, 0.25, 1)
    view = torch.tensor([[[0.1, -0.2, -1.0]]], dtype=F64)

    def f(faces, d, n):  # noqa: ANN001, ANN202
        return OP(faces, sa, d, n, *scalars, view)[0]

    assert torch.autograd.gradcheck(f, [t.clone().requires_grad_() for t in (faces, d, n)])
    for bad, msg in [(view[..., :2], "view of shape"), (view.float(), "view of dtype")]:
        with pytest.raises(RuntimeError, match=msg):
            OP(faces, sa, d, n, *scalars, bad)
        with pytest.raises(RuntimeError, match=msg):
            OP(faces.to("meta"), sa.to("meta"), d.to("meta"), n.to("meta"), *scalars, bad.to("meta"))
    with pytest.raises(NotImplementedError, match="no gradient for view"):
        OP(faces, sa, d, n, *scalars, view.clone().requires_grad_())[0].sum().backward()
