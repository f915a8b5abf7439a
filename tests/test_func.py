"""torch.func transforms over every public function: grad, vjp, jacrev, jvp, jacfwd, vmap and compositions.

Every transform is checked against plain ``torch.autograd`` (the Function that
``torch.library.register_autograd`` generates) in float64 to 1e-10, forward mode also against
central finite differences, and ``vmap`` against a loop over the samples, with a count of the
operator calls (one for the batch).
"""

from __future__ import annotations

import functools
import subprocess
import sys
from collections.abc import Callable

import pytest
import torch
from _util import TOLERANCES, capture_calls
from torch.func import functional_call, grad, jacfwd, jacrev, jvp, vjp, vmap

import torchsat
from torchsat import envmap
from torchsat.nn import BoxFilter2d, box_conv2d

TOL = {"rtol": 1e-10, "atol": 1e-10}
B = 3  # vmapped batch size
_lib = torch.ops.torchsat


def _u(gen: torch.Generator, *shape: int, lo: float = 0.0, hi: float = 1.0) -> torch.Tensor:
    return torch.rand(shape, generator=gen, dtype=torch.float64) * (hi - lo) + lo


def _radii(gen: torch.Generator, *shape: int) -> torch.Tensor:
    """Radii k + u with box edges >= 0.1 pixel from pixel boundaries (no kink within FD steps)."""
    k = torch.randint(0, 3, shape, generator=gen).double()
    u = _u(gen, *shape, lo=0.1, hi=0.4)
    return k + torch.where(torch.rand(shape, generator=gen) < 0.5, u + 0.5, u)


VIEW = torch.tensor([0.1, -0.2, -1.0], dtype=torch.float64)


class Case:
    """A public function, a generator of its float64 arguments, and what it supports."""

    def __init__(
        self,
        name: str,
        fn: Callable,
        make: Callable[[torch.Generator], tuple[torch.Tensor, ...]],
        op: torch._ops.OpOverload,
        twice: tuple[int, ...] = (),
        calls: int = 1,
    ) -> None:
        self.name, self.fn, self.make, self.op, self.twice, self.calls = name, fn, make, op, twice, calls

    def __repr__(self) -> str:
        return self.name


CASES = [
    Case("sat", torchsat.sat, lambda g: (_u(g, 2, 5, 6),), _lib.sat.default, twice=(0,)),
    Case(
        "box_filter",
        lambda x, r: torchsat.box_filter(x, r, border="reflect"),
        lambda g: (_u(g, 2, 3, 6, 7), _radii(g, 2, 1, 6, 7)),
        _lib.box_filter.default,
        twice=(0,),
    ),
    Case(  # radii per plane of a 4-d image: the image gradient by the forward filter
        "box_filter_plane",
        lambda x, r: torchsat.box_filter(x, r, border="reflect"),
        lambda g: (_u(g, 2, 3, 6, 7), _radii(g, 3, 1, 1)),
        _lib.box_filter.default,
        twice=(0,),
    ),
    Case(
        "box_filter_plane_normalize",
        lambda x, r: torchsat.box_filter(x, r, border="normalize"),
        lambda g: (_u(g, 2, 3, 6, 7), _radii(g)),
        _lib.box_filter.default,
        twice=(0,),
    ),
    Case(  # the composed filter (transforms take it): two box_filter calls
        "guided_filter",
        lambda guide, x: torchsat.guided_filter(guide, x, 1.5, 1e-2),
        lambda g: (_u(g, 1, 3, 6, 7), _u(g, 1, 2, 6, 7)),
        _lib.box_filter.default,
        calls=2,
    ),
    Case(  # box edges off the integers (no kink within the finite-difference steps)
        "box_conv2d",
        lambda x, x0, x1, y0, y1: box_conv2d(x, x0, x1, y0, y1),
        lambda g: (
            _u(g, 2, 2, 6, 7),
            _u(g, 2, 3, lo=-1.9, hi=-1.1),
            _u(g, 2, 3, lo=0.1, hi=0.9),
            _u(g, 2, 3, lo=-2.9, hi=-2.1),
            _u(g, 2, 3, lo=-0.9, hi=-0.1),
        ),
        _lib._box_conv2d.default,
    ),
    Case(
        "box_filter_pair",
        lambda x, ry, rx: torchsat.box_filter(x, (ry, rx), border="zero"),
        lambda g: (_u(g, 2, 3, 6, 7), _radii(g, 3, 1, 1), _radii(g, 6, 7)),
        _lib.box_filter.default,
        twice=(0,),
    ),
    Case(
        "box_filter_scalar",
        lambda x, r: torchsat.box_filter(x, r, border="wrap"),
        lambda g: (_u(g, 2, 5, 6), _radii(g)),
        _lib.box_filter.default,
        twice=(0,),
    ),
    Case(
        "box_sample",
        lambda t, c, h: torchsat.box_sample(t, c, h, border="replicate"),
        lambda g: (
            torchsat.sat(_u(g, 2, 2, 6, 7)),
            _u(g, 2, 3, 4, 2, lo=-0.8, hi=0.8),
            _u(g, 2, 3, 4, 2, lo=0.1, hi=0.4),
        ),
        _lib.box_sample.default,
        twice=(0,),
    ),
    Case(
        "box_sample_per_channel",
        lambda t, c, h: torchsat.box_sample(t, c, h, border="symmetric"),
        lambda g: (
            torchsat.sat(_u(g, 2, 2, 6, 7)),
            _u(g, 2, 4, 3, 4, 2, lo=-0.8, hi=0.8),  # two boxes per channel
            _u(g, 2, 4, 3, 4, 2, lo=0.1, hi=0.4),
        ),
        _lib.box_sample.default,
        twice=(0,),
    ),
    Case(
        "box_sample_per_channel_shared",
        lambda t, c, h: torchsat.box_sample(t, c, h, border="normalize"),
        lambda g: (
            torchsat.sat(_u(g, 2, 2, 6, 7)),
            _u(g, 1, 2, 3, 4, 2, lo=-0.8, hi=0.8),  # one grid for the batch
            _u(g, 1, 2, 1, 1, 2, lo=0.1, hi=0.4),  # one half size per channel
        ),
        _lib.box_sample.default,
        twice=(0,),
    ),
    Case(
        "box_sample_image",
        torchsat.box_sample_image,
        lambda g: (_u(g, 2, 2, 6, 7), _u(g, 2, 3, 4, 2, lo=-0.8, hi=0.8), _u(g, 1, 3, 4, 1, lo=0.1, hi=0.4)),
        _lib.box_sample.default,
        twice=(0,),
    ),
    Case(
        "glossy_lookup",
        envmap.glossy_lookup,
        lambda g: (
            _u(g, 1, 2, 2, 8, 8),
            torch.randn(1, 5, 3, generator=g, dtype=torch.float64),
            _u(g, 1, 5, lo=5, hi=60),
        ),
        _lib._glossy_tent_lookup.default,
    ),
    Case(
        "render_glossy",
        lambda f, n, e: envmap.render_glossy(f, n, VIEW, e),
        lambda g: (
            _u(g, 1, 2, 2, 8, 8),
            torch.randn(1, 2, 3, 3, generator=g, dtype=torch.float64),
            _u(g, 1, 2, 3, lo=5, hi=60),
        ),
        _lib._glossy_tent_lookup.default,
    ),
    Case(
        "render_glossy_view",
        lambda f, n, v: envmap.render_glossy(f, n, v, 30.0),
        lambda g: (
            _u(g, 1, 2, 2, 8, 8),
            torch.randn(1, 2, 3, 3, generator=g, dtype=torch.float64),
            torch.randn(1, 1, 1, 3, generator=g, dtype=torch.float64) * 0.2 + VIEW,
        ),
        _lib._glossy_tent_lookup.default,
    ),
    Case(
        "glossy_lookup_box",
        functools.partial(envmap.glossy_lookup, kernel="box"),
        lambda g: (
            _u(g, 1, 2, 2, 8, 8),
            torch.randn(1, 5, 3, generator=g, dtype=torch.float64),
            _u(g, 1, 5, lo=5, hi=60),
        ),
        _lib._glossy_lookup.default,
    ),
    Case(
        "render_glossy_box",
        lambda f, n, e: envmap.render_glossy(f, n, VIEW, e, kernel="box"),
        lambda g: (
            _u(g, 1, 2, 2, 8, 8),
            torch.randn(1, 2, 3, 3, generator=g, dtype=torch.float64),
            _u(g, 1, 2, 3, lo=5, hi=60),
        ),
        _lib._glossy_lookup.default,
    ),
]
TWICE = [c for c in CASES if c.twice]


def _argnums(args) -> tuple[int, ...]:
    return tuple(range(len(args)))


def _weights(case: Case, args, gen) -> torch.Tensor:
    out = case.fn(*args)
    return torch.randn(out.shape, generator=gen, dtype=out.dtype)


def _autograd_jacobian(case: Case, args) -> tuple[torch.Tensor, ...]:
    """Plain reverse-mode autograd (the Function torch.library generates), row by row."""
    return torch.autograd.functional.jacobian(case.fn, args, vectorize=False)


# ------------------------------------------------------------------------ reverse mode
@pytest.mark.parametrize("case", CASES, ids=repr)
@pytest.mark.parametrize("transform", ["grad", "vjp", "jacrev"])
def test_reverse_mode(case: Case, transform: str, gen: torch.Generator) -> None:
    args = case.make(gen)
    w = _weights(case, args, gen)
    leaves = [a.clone().requires_grad_() for a in args]
    expected = torch.autograd.grad(case.fn(*leaves), leaves, w)
    if transform == "grad":
        got = grad(lambda *a: (case.fn(*a) * w).sum(), argnums=_argnums(args))(*args)
    elif transform == "vjp":
        _, vjp_fn = vjp(case.fn, *args)
        got = vjp_fn(w)
    else:
        jac = jacrev(case.fn, argnums=_argnums(args))(*args)
        got = [(j * w.reshape(*w.shape, *([1] * a.dim()))).sum(tuple(range(w.dim()))) for j, a in zip(jac, args)]
    for g, e in zip(got, expected):
        torch.testing.assert_close(g, e, **TOL)


# ------------------------------------------------------------------------ forward mode
def _finite_difference(case: Case, args, tangents, eps: float = 1e-6) -> torch.Tensor:
    plus = case.fn(*(a + eps * t for a, t in zip(args, tangents)))
    minus = case.fn(*(a - eps * t for a, t in zip(args, tangents)))
    return (plus - minus) / (2 * eps)


def _contract(x: torch.Tensor, keep: int) -> torch.Tensor:
    """``x`` summed over every dimension after the first ``keep`` (none for a 0-d argument)."""
    dims = tuple(range(keep, x.dim()))
    return x.sum(dims) if dims else x


@pytest.mark.parametrize("case", CASES, ids=repr)
def test_jvp(case: Case, gen: torch.Generator) -> None:
    args = case.make(gen)
    tangents = tuple(torch.randn(a.shape, generator=gen, dtype=a.dtype) for a in args)
    out, tangent = jvp(case.fn, args, tangents)
    torch.testing.assert_close(out, case.fn(*args), **TOL)
    # against reverse mode: J t, one Jacobian block per argument
    jac = _autograd_jacobian(case, args)
    expected = sum(_contract(j * t, out.dim()) for j, t in zip(jac, tangents))
    torch.testing.assert_close(tangent, expected, **TOL)
    torch.testing.assert_close(tangent, _finite_difference(case, args, tangents), rtol=1e-6, atol=1e-6)
    assert tangent.abs().max() > 0  # never a silent zero


@pytest.mark.parametrize("case", CASES, ids=repr)
def test_jacfwd(case: Case, gen: torch.Generator) -> None:
    args = case.make(gen)
    for got, expected in zip(jacfwd(case.fn, argnums=_argnums(args))(*args), _autograd_jacobian(case, args)):
        torch.testing.assert_close(got, expected, **TOL)


@pytest.mark.parametrize("case", CASES, ids=repr)
def test_forward_ad(case: Case, gen: torch.Generator) -> None:
    """``torch.autograd.forward_ad`` (no torch.func): the outputs of dual inputs carry their tangents."""
    import torch.autograd.forward_ad as fwad

    args = case.make(gen)
    tangents = tuple(torch.randn(a.shape, generator=gen, dtype=a.dtype) for a in args)
    with fwad.dual_level():
        out = case.fn(*(fwad.make_dual(a, t) for a, t in zip(args, tangents)))
        tangent = fwad.unpack_dual(out).tangent
    assert tangent is not None
    torch.testing.assert_close(tangent, jvp(case.fn, args, tangents)[1], **TOL)


# ------------------------------------------------------------------------------- vmap
def _subsets(n: int) -> list[tuple[bool, ...]]:
    return [tuple(bool(m >> i & 1) for i in range(n)) for m in range(1, 2**n)]


def _check_vmap(case: Case, which: tuple[bool, ...], gen: torch.Generator) -> None:
    samples = [case.make(gen) for _ in range(B)]
    # batched arguments: B samples stacked at dim 0 or 1; the others from the first sample
    in_dims = tuple((i % 2 if samples[0][i].dim() >= 1 else 0) if b else None for i, b in enumerate(which))
    args = [torch.stack([s[i] for s in samples], d) if d is not None else samples[0][i] for i, d in enumerate(in_dims)]
    out: list[torch.Tensor] = []
    calls = capture_calls(case.op, lambda: out.append(vmap(case.fn, in_dims=in_dims)(*args)))
    expected = torch.stack([case.fn(*(s[i] if b else samples[0][i] for i, b in enumerate(which))) for s in samples])
    torch.testing.assert_close(out[0], expected, **TOL, msg=lambda m: f"batched {which}: {m}")
    assert len(calls) == case.calls, f"batched {which}: {len(calls)} calls of {case.op}"


@pytest.mark.parametrize("case", CASES, ids=repr)
def test_vmap(case: Case, gen: torch.Generator) -> None:
    """Every combination of batched and unbatched arguments, the batch dim first or second: one op call."""
    for which in _subsets(len(case.make(gen))):
        _check_vmap(case, which, gen)


@pytest.mark.parametrize("case", CASES, ids=repr)
def test_vmap_under_plain_autograd_and_forward_ad(case: Case, gen: torch.Generator) -> None:
    """vmap of tensors that require grad or carry tangents keeps the derivatives (no shortcut past autograd)."""
    samples = [case.make(gen) for _ in range(B)]
    args = [torch.stack([s[i] for s in samples]) for i in range(len(samples[0]))]
    argnums = _argnums(samples[0])
    leaves = [a.clone().requires_grad_() if i in argnums else a for i, a in enumerate(args)]
    out = vmap(case.fn)(*leaves)
    weight = torch.randn(out.shape, generator=gen, dtype=out.dtype)
    got = torch.autograd.grad((out * weight).sum(), [leaves[i] for i in argnums])
    per = [[s[i].clone().requires_grad_() if i in argnums else s[i] for i in range(len(s))] for s in samples]
    expected = [
        torch.autograd.grad((case.fn(*p) * weight[k]).sum(), [p[i] for i in argnums]) for k, p in enumerate(per)
    ]
    for j in range(len(argnums)):
        torch.testing.assert_close(got[j], torch.stack([e[j] for e in expected]), rtol=1e-10, atol=1e-10)
    tangents = [torch.randn(a.shape, generator=gen, dtype=a.dtype) for a in args]
    with torch.autograd.forward_ad.dual_level():
        fad = torch.autograd.forward_ad
        duals = [fad.make_dual(a, t) if i in argnums else a for i, (a, t) in enumerate(zip(args, tangents))]
        tangent = fad.unpack_dual(vmap(case.fn)(*duals)).tangent

    def batched(*primals):
        return vmap(case.fn)(*[primals[argnums.index(i)] if i in argnums else a for i, a in enumerate(args)])

    _, want = jvp(batched, tuple(args[i] for i in argnums), tuple(tangents[i] for i in argnums))
    assert tangent is not None
    torch.testing.assert_close(tangent, want, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("case", CASES, ids=repr)
def test_vmap_grad(case: Case, gen: torch.Generator) -> None:
    """Per-sample gradients, every argument batched and then only the first (shared parameters)."""
    samples = [case.make(gen) for _ in range(B)]

    def loss(*a):
        return (case.fn(*a) ** 2).sum()

    argnums = _argnums(samples[0])
    for batched_first_only in (False, True):
        in_dims = tuple(0 if i == 0 or not batched_first_only else None for i in argnums)
        args = [torch.stack([s[i] for s in samples]) if d == 0 else samples[0][i] for i, d in enumerate(in_dims)]
        got = vmap(grad(loss, argnums=argnums), in_dims=in_dims)(*args)
        for k, s in enumerate(samples):
            per = [s[i] if d == 0 else samples[0][i] for i, d in enumerate(in_dims)]
            leaves = [a.clone().requires_grad_() for a in per]
            expected = torch.autograd.grad(loss(*leaves), leaves)
            for g, e in zip(got, expected):
                torch.testing.assert_close(g[k], e, **TOL)


# ------------------------------------------------------------------------ second order
@pytest.mark.parametrize("case", TWICE, ids=repr)
@pytest.mark.parametrize("outer", ["jacrev", "jacfwd"])
def test_second_order(case: Case, outer: str, gen: torch.Generator) -> None:
    """jacrev(jacrev(...)) and jacfwd(jacrev(...)) of a non-quadratic loss against autograd's Hessian."""
    args = case.make(gen)
    k = case.twice[0]

    def loss(a):
        out = case.fn(*args[:k], a, *args[k + 1 :])
        return (out**2).sum() + out.sin().sum()

    hessian = (jacrev if outer == "jacrev" else jacfwd)(jacrev(loss))(args[k])
    torch.testing.assert_close(hessian, torch.autograd.functional.hessian(loss, args[k]), **TOL)


def test_second_order_unsupported_paths_raise(gen: torch.Generator) -> None:
    x, r = _u(gen, 1, 5, 6), _radii(gen, 5, 6)
    with pytest.raises(NotImplementedError, match="radius"):
        jacrev(jacrev(lambda r: torchsat.box_filter(x, r).sum()))(r)
    with pytest.raises(NotImplementedError, match="radius"):
        jacfwd(jacrev(lambda r: torchsat.box_filter(x, r).sum()))(r)
    faces, d, n = next(c for c in CASES if c.name == "glossy_lookup").make(gen)
    with pytest.raises(NotImplementedError, match="double backward|forward-mode derivatives of its gradients"):
        jacfwd(jacrev(lambda f: envmap.glossy_lookup(f, d, n).sum()))(faces)


# --------------------------------------------------------------------- compile, export
@pytest.mark.parametrize("case", CASES, ids=repr)
def test_compile_grad(case: Case, gen: torch.Generator) -> None:
    """torch.compile(fullgraph=True) of a function taking torch.func.grad through the op matches eager."""
    torch._dynamo.reset()
    args = case.make(gen)

    def f(*a):
        return grad(lambda *b: (case.fn(*b) ** 2).sum(), argnums=_argnums(a))(*a)

    for got, expected in zip(torch.compile(f, fullgraph=True)(*args), f(*args)):
        torch.testing.assert_close(got, expected, **TOL)


def test_export_and_plain_autograd_still_work(gen: torch.Generator) -> None:
    class M(torch.nn.Module):
        def forward(self, x, r, c, h):
            t = torchsat.sat(x)
            return torchsat.box_filter(x, r).sum() + torchsat.box_sample(t, c, h).sum()

    x, c, h = _u(gen, 2, 2, 6, 7), _u(gen, 2, 3, 4, 2, lo=-0.8, hi=0.8), _u(gen, 2, 3, 4, 2, lo=0.1, hi=0.4)
    r = _radii(gen, 6, 7)
    ep = torch.export.export(M(), (x, r, c, h))
    torch.testing.assert_close(ep.module()(x, r, c, h), M()(x, r, c, h), **TOL)
    leaves = [a.clone().requires_grad_() for a in (x, r, c, h)]
    torch.testing.assert_close(
        torch.autograd.grad(M()(*leaves), leaves), grad(lambda *a: M()(*a), argnums=(0, 1, 2, 3))(x, r, c, h), **TOL
    )


# ------------------------------------------------------------------------- modules
class SmallModel(torch.nn.Module):
    """A learnable blur of a normal map, rendered as a glossy surface under a learnable environment."""

    def __init__(self, gen: torch.Generator) -> None:
        super().__init__()
        self.blur = BoxFilter2d(1.3, learnable=True, per_channel=3, border="replicate")
        self.render = envmap.GlossyRenderer()
        self.faces = torch.nn.Parameter(_u(gen, 1, 2, 3, 8, 8))

    def forward(self, normals: torch.Tensor) -> torch.Tensor:  # (1, 3, H, W)
        n = self.blur(normals).permute(0, 2, 3, 1)
        return self.render(self.faces, n, VIEW, 40.0)


def test_vmap_grad_functional_call_per_sample_gradients(gen: torch.Generator) -> None:
    model = SmallModel(gen).double()
    params = {k: v.detach() for k, v in model.named_parameters()}
    normals = torch.randn(B, 1, 3, 5, 6, generator=gen, dtype=torch.float64) + VIEW.neg().reshape(1, 1, 3, 1, 1)
    targets = _u(gen, B, 1, 3, 5, 6)

    def loss(p, x, y):
        return ((functional_call(model, p, (x,)) - y) ** 2).mean()

    per_sample = vmap(grad(loss), in_dims=(None, 0, 0))(params, normals, targets)
    for k in range(B):
        model.zero_grad()
        loss(dict(model.named_parameters()), normals[k], targets[k]).backward()
        for name, p in model.named_parameters():
            assert per_sample[name][k].abs().max() > 0
            torch.testing.assert_close(per_sample[name][k], p.grad, **TOL)


# ------------------------------------------------------------------- memory format
def test_channels_last_in_out_and_gradients(gen: torch.Generator) -> None:
    x = _u(gen, 2, 3, 6, 7).contiguous(memory_format=torch.channels_last)
    r = _radii(gen, 2, 1, 6, 7)
    for radius in (1.7, r, (r, 0.9)):
        out = torchsat.box_filter(x, radius)
        assert out.is_contiguous(memory_format=torch.channels_last) and not out.is_contiguous()
        # the channels-last kernels sum in another order: float64 rounding apart
        torch.testing.assert_close(out, torchsat.box_filter(x.contiguous(), radius), rtol=1e-12, atol=1e-12)
    leaf = x.detach().requires_grad_()
    w = torch.randn(x.shape, generator=gen, dtype=x.dtype)
    for radius in (1.7, r.clone().requires_grad_()):

        def loss(a, radius=radius):
            return (torchsat.box_filter(a, radius) * w).sum()

        (g,) = torch.autograd.grad(loss(leaf), leaf)
        assert g.is_contiguous(memory_format=torch.channels_last)
        g_func = grad(loss)(x)
        assert g_func.is_contiguous(memory_format=torch.channels_last)
        torch.testing.assert_close(g_func, g, **TOL)


# ------------------------------------------------------------------------- lazy import
def test_submodules_are_lazy_attributes() -> None:
    code = (
        "import sys, torchsat\n"
        "assert 'torchsat.envmap' not in sys.modules and 'torchsat.io' not in sys.modules\n"
        "assert {'envmap', 'io', 'functional', 'nn', 'ops'} <= set(dir(torchsat))\n"
        "assert torchsat.envmap.glossy_lookup is not None\n"
        "import importlib.util\n"
        "if importlib.util.find_spec('OpenImageIO'):  # the io extra\n"
        "    assert torchsat.io.read_image is not None\n"
        "try:\n    torchsat.nope\nexcept AttributeError as e:\n    assert 'nope' in str(e)\n"
        "else:\n    raise SystemExit('no AttributeError')\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.float16])
@pytest.mark.parametrize("shape", [(1, 1), (5, 1), (0, 4), (3, 7, 9)], ids=str)
def test_vmap_dtypes_shapes_strides(dtype: torch.dtype, shape: tuple[int, ...], gen: torch.Generator) -> None:
    """vmap of sat and box_filter on odd, 1x1 and empty planes, non-contiguous, in every floating dtype."""
    x = _u(gen, *shape, B).to(dtype).movedim(-1, 0)  # (B, *shape), batch dim of stride 1
    r = _radii(gen, B, *shape[-2:]) if 0 not in shape else torch.full((B, *shape[-2:]), 1.3, dtype=torch.float64)
    pairs = [
        (vmap(torchsat.sat)(x), torch.stack([torchsat.sat(xi) for xi in x])),
        (vmap(torchsat.box_filter)(x, r), torch.stack([torchsat.box_filter(xi, ri) for xi, ri in zip(x, r)])),
        (
            vmap(lambda xi: torchsat.box_filter(xi, (0.7, 2.2), border="wrap"))(x),
            torch.stack([torchsat.box_filter(xi, (0.7, 2.2), border="wrap") for xi in x]),
        ),
    ]
    rtol, atol = TOLERANCES[dtype]  # the batch may take another kernel path (per-plane sums, threads)
    for got, expected in pairs:
        assert got.dtype == expected.dtype and got.shape == expected.shape
        torch.testing.assert_close(got, expected, rtol=rtol, atol=atol)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_vmap_box_sample_float32_one_table_many_grids(dtype: torch.dtype, gen: torch.Generator) -> None:
    """A shared table with per-sample grids (folded into the output rows) in float32 and float64."""
    table = torchsat.sat(_u(gen, 2, 3, 5, 9)).to(dtype)
    grids = _u(gen, B, 2, 1, 7, 2, lo=-1.2, hi=1.2).to(dtype)
    half = _u(gen, B, 2, 1, 7, 2, lo=0.0, hi=0.7).to(dtype)
    got = vmap(torchsat.box_sample, in_dims=(None, 0, 0))(table, grids, half)
    expected = torch.stack([torchsat.box_sample(table, g, h) for g, h in zip(grids, half)])
    torch.testing.assert_close(got, expected, rtol=TOLERANCES[dtype][0], atol=TOLERANCES[dtype][1])


@pytest.mark.parametrize("grid_batch", [2, 1])
def test_vmap_box_sample_per_channel_one_table_many_grids(grid_batch: int, gen: torch.Generator) -> None:
    """A shared table with per-sample per-channel grids (folded into the output rows)."""
    table = torchsat.sat(_u(gen, 2, 3, 5, 9))
    grids = _u(gen, B, grid_batch, 6, 2, 7, 2, lo=-1.2, hi=1.2)
    half = _u(gen, B, 1, 6, 1, 1, 2, lo=0.0, hi=0.7)
    got = vmap(torchsat.box_sample, in_dims=(None, 0, 0))(table, grids, half)
    expected = torch.stack([torchsat.box_sample(table, g, h) for g, h in zip(grids, half)])
    torch.testing.assert_close(got, expected, **TOL)


def test_operators_compose_directly(gen: torch.Generator) -> None:
    """torch.ops.torchsat.* themselves (here the fused glossy lookup with a view, which the public
    functions only use outside torch.func): jvp against autograd, vmap against a loop."""
    margin = envmap.DEFAULT_MARGIN
    solid = envmap.face_texel_solid_angle(8, margin=margin)
    scalars = (1 + margin, envmap.seam_band(margin), envmap.MIN_BOX_TEXELS, envmap.MAX_HALF_ANGLE, 0.05, [1.0], [1.0])
    view = torch.tensor([[[0.1, -0.2, -1.0]]], dtype=torch.float64)

    def f(faces, normals, exponent):
        return _lib._glossy_lookup(faces, solid, normals, exponent, *scalars, view)[0]

    args = (
        _u(gen, 1, 2, 2, 8, 8),
        torch.randn(1, 6, 3, generator=gen, dtype=torch.float64),
        _u(gen, 1, 6, lo=5, hi=60),
    )
    tangents = tuple(torch.randn(a.shape, generator=gen, dtype=a.dtype) for a in args)
    jac = torch.autograd.functional.jacobian(f, args)
    expected = sum(_contract(j * t, 3) for j, t in zip(jac, tangents))
    torch.testing.assert_close(jvp(f, args, tangents)[1], expected, **TOL)
    normals = torch.randn(B, 1, 6, 3, generator=gen, dtype=torch.float64)
    torch.testing.assert_close(
        vmap(f, in_dims=(None, 0, None))(args[0], normals, args[2]),
        torch.stack([f(args[0], nk, args[2]) for nk in normals]),
        **TOL,
    )
