"""Tests of torchsat.nn: the module twins of sat, box_sample and box_filter."""

from __future__ import annotations

import io

import pytest
import torch
import torch.nn.functional as F
from torch import nn

import torchsat
from torchsat import envmap
from torchsat.nn import SAT, BoxFilter2d, BoxSample

BORDERS = ["zeros", "normalize", "replicate", "reflect", "symmetric", "circular"]


def rand(*shape: int, seed: int, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    return torch.rand(*shape, generator=torch.Generator().manual_seed(seed), dtype=dtype)


# --------------------------------------------------------------------------------------------
# BoxFilter2d: values against the functional op
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("border", BORDERS)
@pytest.mark.parametrize("radius", [0.0, 1.5, 2.3, (0.5, 3.75)])
def test_box_filter2d_equals_functional(border: str, radius: float | tuple[float, float]) -> None:
    x = rand(2, 3, 9, 13, seed=1)
    module = BoxFilter2d(radius, border=border).double()
    out = module(x)
    assert out.shape == x.shape and out.dtype == x.dtype
    torch.testing.assert_close(out, torchsat.box_filter(x, radius, border=border), rtol=0, atol=0)


@pytest.mark.parametrize("shape", [(7, 5), (4, 7, 5), (2, 3, 4, 7, 5)])
def test_box_filter2d_any_leading_dims(shape: tuple[int, ...]) -> None:
    x = rand(*shape, seed=2)
    out = BoxFilter2d(1.25).double()(x)
    assert out.shape == x.shape
    torch.testing.assert_close(out, torchsat.box_filter(x, 1.25), rtol=0, atol=0)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_box_filter2d_per_channel_equals_channel_by_channel(dtype: torch.dtype) -> None:
    x = rand(2, 3, 10, 12, seed=3, dtype=dtype)
    radii = [0.75, 2.0, 4.4]
    module = BoxFilter2d(1.0, per_channel=3).to(dtype)
    module.fixed_radius.copy_(torch.tensor(radii, dtype=torch.float64))
    out = module(x)
    tol = 1e-12 if dtype == torch.float64 else 1e-6
    for c, r in enumerate(radii):
        torch.testing.assert_close(out[:, c : c + 1], torchsat.box_filter(x[:, c : c + 1], r), rtol=tol, atol=tol)


def test_box_filter2d_anisotropic_per_channel_learnable() -> None:
    x = rand(1, 2, 11, 9, seed=4)
    module = BoxFilter2d((1.5, 0.5), learnable=True, per_channel=2).double()
    with torch.no_grad():
        module.raw_radius.copy_(torch.tensor([[0.3, 1.1], [2.0, -0.4]]))
    radius = F.softplus(module.raw_radius.detach())
    out = module(x)
    for c in range(2):
        ry, rx = radius[c].tolist()
        ref = torchsat.box_filter(x[:, c : c + 1], (ry, rx))
        torch.testing.assert_close(out[:, c : c + 1], ref, rtol=1e-12, atol=1e-12)


def test_box_filter2d_forward_radius_overrides_stored() -> None:
    x = rand(2, 3, 8, 10, seed=5)
    radius_map = 4 * rand(2, 1, 8, 10, seed=6)
    module = BoxFilter2d(2.0, learnable=True, per_channel=3).double()
    out = module(x, radius_map)
    torch.testing.assert_close(out, torchsat.box_filter(x, radius_map), rtol=0, atol=0)
    pair = (radius_map, 0.5 + radius_map.flip(-1))
    torch.testing.assert_close(module(x, pair), torchsat.box_filter(x, pair), rtol=0, atol=0)
    # Nothing flows to the stored radius when it was overridden.
    module(x.requires_grad_(), radius_map).sum().backward()
    assert module.raw_radius.grad is None and x.grad is not None


# --------------------------------------------------------------------------------------------
# BoxFilter2d: the learnable radius
# --------------------------------------------------------------------------------------------


def test_learnable_radius_softplus_parametrisation() -> None:
    module = BoxFilter2d(2.5, learnable=True)
    assert isinstance(module.raw_radius, nn.Parameter)
    assert "fixed_radius" not in dict(module.named_buffers())
    torch.testing.assert_close(module.radius, torch.tensor(2.5), rtol=1e-6, atol=0)
    torch.testing.assert_close(module.radius, F.softplus(module.raw_radius))
    # However far the optimiser pushes the raw parameter, the radius stays >= 0 and usable.
    x = rand(1, 1, 6, 6, seed=7, dtype=torch.float32)
    for raw in (-200.0, -20.0, 0.0, 40.0):
        with torch.no_grad():
            module.raw_radius.fill_(raw)
        assert float(module.radius.detach()) >= 0
        assert torch.isfinite(module(x)).all()
    # Large radii are represented exactly enough (stable inverse softplus).
    torch.testing.assert_close(BoxFilter2d(500.0, learnable=True).radius, torch.tensor(500.0))


def test_learnable_radius_gradient_matches_finite_difference() -> None:
    x = rand(1, 3, 12, 12, seed=8)
    w = rand(1, 3, 12, 12, seed=9)
    module = BoxFilter2d(1.3, learnable=True, per_channel=3, border="reflect").double()
    with torch.no_grad():
        module.raw_radius.copy_(torch.tensor([0.2, 1.7, 2.9], dtype=torch.float64))

    def loss(raw: torch.Tensor) -> torch.Tensor:
        r = F.softplus(raw).view(3, 1, 1)
        return (torchsat.box_filter(x, r, border="reflect") * w).sum()

    (module(x) * w).sum().backward()
    grad = module.raw_radius.grad
    assert grad is not None and grad.shape == (3,) and torch.isfinite(grad).all() and (grad != 0).all()
    raw = module.raw_radius.detach().clone().requires_grad_()
    assert torch.autograd.gradcheck(loss, (raw,))
    torch.testing.assert_close(grad, torch.autograd.grad(loss(raw), raw)[0], rtol=1e-10, atol=1e-12)


def test_learnable_radius_moves_to_target() -> None:
    x = rand(2, 3, 32, 32, seed=10, dtype=torch.float32)
    targets = torch.tensor([1.2, 2.5, 4.0])
    with torch.no_grad():
        wanted = torch.cat([torchsat.box_filter(x[:, c : c + 1], float(targets[c])) for c in range(3)], 1)
    module = BoxFilter2d(2.0, learnable=True, per_channel=3)
    opt = torch.optim.Adam(module.parameters(), lr=0.1)
    losses = []
    for _ in range(60):
        loss = F.mse_loss(module(x), wanted)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.05 * losses[0]
    torch.testing.assert_close(module.radius.detach(), targets, rtol=0, atol=0.15)


# --------------------------------------------------------------------------------------------
# BoxFilter2d: repr, state_dict, devices/dtypes, errors
# --------------------------------------------------------------------------------------------


def test_box_filter2d_repr() -> None:
    assert repr(BoxFilter2d()) == "BoxFilter2d(radius=1, border='normalize')"
    assert repr(BoxFilter2d(2.5, border="wrap")) == "BoxFilter2d(radius=2.5, border='circular')"
    assert repr(BoxFilter2d((1.0, 3.0), learnable=True)) == (
        "BoxFilter2d(radius=[1, 3], learnable=True, border='normalize')"
    )
    assert repr(BoxFilter2d(1.5, learnable=True, per_channel=2, border="reflect", offset="mean")) == (
        "BoxFilter2d(radius=[1.5, 1.5], learnable=True, per_channel=2, border='reflect', offset='mean')"
    )
    assert repr(BoxFilter2d(1.0, per_channel=12)) == (
        "BoxFilter2d(radius=[1, 1, 1, 1, ..., 1, 1], per_channel=12, border='normalize')"
    )
    # The repr shows the current (trained) radius, not the initial one.
    module = BoxFilter2d(1.0, learnable=True)
    with torch.no_grad():
        module.raw_radius.fill_(float(torch.log(torch.expm1(torch.tensor(3.25)))))
    assert repr(module) == "BoxFilter2d(radius=3.25, learnable=True, border='normalize')"
    assert "BoxFilter2d(radius=1.5" in repr(nn.Sequential(BoxFilter2d(1.5), nn.ReLU()))


@pytest.mark.parametrize("learnable", [False, True])
def test_box_filter2d_state_dict_round_trip(learnable: bool) -> None:
    x = rand(2, 3, 9, 9, seed=11, dtype=torch.float32)
    module = BoxFilter2d(1.5, learnable=learnable, per_channel=3, border="replicate")
    with torch.no_grad():
        (module.raw_radius if learnable else module.fixed_radius).add_(torch.tensor([0.1, 0.7, 1.3]))
    state = module.state_dict()
    assert list(state) == (["raw_radius"] if learnable else ["fixed_radius"])
    buffer = io.BytesIO()
    torch.save(state, buffer)
    buffer.seek(0)
    restored = BoxFilter2d(1.5, learnable=learnable, per_channel=3, border="replicate")
    restored.load_state_dict(torch.load(buffer, weights_only=True))
    torch.testing.assert_close(restored.radius, module.radius, rtol=0, atol=0)
    torch.testing.assert_close(restored(x), module(x), rtol=0, atol=0)
    with pytest.raises(RuntimeError, match="raw_radius|fixed_radius"):
        BoxFilter2d(1.5, learnable=not learnable, per_channel=3).load_state_dict(state)


def test_box_filter2d_to_dtype_moves_radius() -> None:
    module = BoxFilter2d(1.5, learnable=True, per_channel=2).double()
    assert module.raw_radius.dtype == torch.float64
    fixed = BoxFilter2d(1.5).double()
    assert fixed.fixed_radius.dtype == torch.float64
    x = rand(1, 2, 6, 7, seed=12)
    assert module(x).dtype == torch.float64


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"radius": -1.0}, r"expected radius to be finite and >= 0, but got -1.0"),
        ({"radius": float("nan")}, r"expected radius to be finite and >= 0, but got nan"),
        ({"radius": (1.0, float("inf"))}, r"expected radius to be finite and >= 0, but got \(1.0, inf\)"),
        ({"radius": (1.0, 2.0, 3.0)}, r"expected radius as a number or a pair \(ry, rx\), but got shape \(3,\)"),
        ({"radius": 0.0, "learnable": True}, r"expected radius > 0 when learnable \(softplus .*\), but got 0.0"),
        ({"per_channel": 0}, r"expected per_channel to be None or an int >= 1, but got 0"),
        ({"per_channel": 2.0}, r"expected per_channel to be None or an int >= 1, but got 2.0"),
        ({"per_channel": True}, r"expected per_channel to be None or an int >= 1, but got True"),
    ],
)
def test_box_filter2d_bad_arguments(kwargs: dict, match: str) -> None:
    """Wrong values: the functions' error type (RuntimeError) and wording, naming the module."""
    with pytest.raises(RuntimeError, match=r"^BoxFilter2d\(\): " + match):
        BoxFilter2d(**kwargs)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"radius": "1.5"}, r"expected radius to be a number or a pair \(ry, rx\), but got str"),
        ({"radius": None}, r"expected radius to be a number or a pair \(ry, rx\), but got NoneType"),
        ({"offset": [0.5]}, r"expected offset to be None, a number or 'mean', but got list"),
    ],
)
def test_box_filter2d_bad_argument_types(kwargs: dict, match: str) -> None:
    """Arguments of the wrong Python type: TypeError, in the same wording."""
    with pytest.raises(TypeError, match=r"^BoxFilter2d\(\): " + match):
        BoxFilter2d(**kwargs)


def test_box_filter2d_bad_border() -> None:
    """The border rule of the functions (ops._check_border): one wording, one error type."""
    with pytest.raises(RuntimeError, match=r"BoxFilter2d\(\): border must be one of .*'circular'.*, but got 'mirror'"):
        BoxFilter2d(1.0, border="mirror")
    assert BoxFilter2d(1.0, border="wrap").border == "circular"


def test_box_filter2d_per_channel_mismatch() -> None:
    module = BoxFilter2d(1.0, per_channel=3)
    want = r"BoxFilter2d\(per_channel=3\)\(\): expected input of shape \(\.\.\., 3, H, W\), but got "
    with pytest.raises(RuntimeError, match=want + r"\(2, 4, 5, 5\)"):
        module(torch.rand(2, 4, 5, 5))
    with pytest.raises(RuntimeError, match=want + r"\(5, 5\)"):
        module(torch.rand(5, 5))


# --------------------------------------------------------------------------------------------
# SAT and BoxSample
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("algorithm", ["auto", "doubling"])
@pytest.mark.parametrize("dtype", [None, torch.float64])
def test_sat_module_equals_functional(algorithm: str, dtype: torch.dtype | None) -> None:
    x = rand(2, 3, 7, 9, seed=13, dtype=torch.float32)
    out = SAT(dtype=dtype, algorithm=algorithm)(x)
    ref = torchsat.sat(x, dtype=dtype, algorithm=algorithm)
    assert out.shape == (2, 3, 8, 10) and out.dtype == (dtype or torch.float32)
    torch.testing.assert_close(out, ref, rtol=0, atol=0)
    cumsum = F.pad(x.double().cumsum(-1).cumsum(-2), (1, 0, 1, 0))
    torch.testing.assert_close(out.double(), cumsum, rtol=1e-6, atol=1e-5)


def test_sat_module_repr_and_errors() -> None:
    assert repr(SAT()) == "SAT(dtype=None, algorithm='auto')"
    assert repr(SAT(torch.float64, "doubling")) == "SAT(dtype=torch.float64, algorithm='doubling')"
    # the rule and wording of torchsat.sat's own check, naming the module
    with pytest.raises(RuntimeError, match=r"^SAT\(\): algorithm must be 'auto' or 'doubling', but got 'scan'"):
        SAT(algorithm="scan")
    with pytest.raises(RuntimeError, match=r"^sat\(\): algorithm must be 'auto' or 'doubling', but got 'scan'"):
        torchsat.sat(torch.ones(2, 2), algorithm="scan")
    with pytest.raises(TypeError, match=r"^SAT\(\): expected dtype to be None or a torch.dtype, but got str"):
        SAT(dtype="float64")  # type: ignore[arg-type]


@pytest.mark.parametrize("border", BORDERS)
def test_box_sample_module_equals_functional(border: str) -> None:
    image = rand(2, 3, 10, 14, seed=14)
    table = torchsat.sat(image)
    grid = 2.4 * rand(2, 5, 6, 2, seed=15) - 1.2
    half = 0.4 * rand(2, 5, 6, 2, seed=16)
    module = BoxSample(border=border)
    out = module(table, grid, half)
    assert out.shape == (2, 3, 5, 6)
    torch.testing.assert_close(out, torchsat.box_sample(table, grid, half, border=border), rtol=0, atol=0)


def test_box_sample_module_whole_image_mean() -> None:
    image = rand(1, 2, 6, 8, seed=17)
    out = BoxSample()(
        torchsat.sat(image), torch.zeros(1, 1, 1, 2, dtype=torch.float64), torch.ones(2, dtype=torch.float64)
    )
    torch.testing.assert_close(out.flatten(), image.mean((-2, -1)).flatten(), rtol=1e-12, atol=1e-12)


def test_box_sample_module_repr_and_errors() -> None:
    assert repr(BoxSample()) == "BoxSample(border='zeros')"
    assert repr(BoxSample("wrap")) == "BoxSample(border='circular')"
    with pytest.raises(RuntimeError, match=r"BoxSample\(\): border must be one of .*, but got 'clamp'"):
        BoxSample("clamp")


# --------------------------------------------------------------------------------------------
# torch.compile and torch.export
# --------------------------------------------------------------------------------------------


class EveryOp(nn.Module):
    """A toy model that calls every torchsat op (and, with ``glossy``, the environment-map lookup)."""

    def __init__(self, glossy: bool = True) -> None:
        super().__init__()
        self.glossy = glossy
        self.blur = BoxFilter2d(1.5, learnable=True, per_channel=3, border="reflect")
        self.table = SAT()
        self.sample = BoxSample(border="wrap")
        self.mix = nn.Conv2d(3, 3, 1)
        self.log_exponent = nn.Parameter(torch.tensor([1.0, 3.0, 5.0]))

    def forward(self, x: torch.Tensor, grid: torch.Tensor, half: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
        y = self.mix(self.blur(x))  # (N, 3, 16, 20)
        y = y + torchsat.box_filter(x, 0.5 + x[:, :1].detach(), border="zero")  # per-pixel radius
        sampled = self.sample(self.table(y), grid, half)  # (N, C, Ho, Wo)
        out = sampled.mean() + y.square().mean()
        if self.glossy:
            faces = torch.stack([y[..., :8, :8], y[..., 8:, 8:16]], dim=1)  # (N, 2, C, 8, 8)
            out = out + envmap.glossy_lookup(faces, dirs, self.log_exponent.exp()).mean()  # (N, C, P)
        return out


def _inputs(seed: int) -> tuple[torch.Tensor, ...]:
    x = rand(2, 3, 16, 20, seed=seed, dtype=torch.float32)
    grid = 2 * rand(2, 4, 5, 2, seed=seed + 1, dtype=torch.float32) - 1
    half = 0.05 + 0.3 * rand(2, 4, 5, 2, seed=seed + 2, dtype=torch.float32)
    dirs = 2 * rand(2, 3, 3, seed=seed + 3, dtype=torch.float32) - 1
    return x, grid, half, dirs


def _grads(model: nn.Module, fn, args: tuple[torch.Tensor, ...]) -> tuple[torch.Tensor, list[torch.Tensor]]:  # noqa: ANN001
    model.zero_grad(set_to_none=True)
    args = tuple(a.clone().requires_grad_() for a in args)
    out = fn(*args)
    out.backward()
    return out.detach(), [a.grad for a in args] + [p.grad for p in model.parameters()]


def _check_compiled_matches_eager(model: nn.Module) -> None:
    torch._dynamo.reset()
    compiled = torch.compile(model, fullgraph=True)
    for seed in (20, 30):  # a second call reuses the compiled graph
        args = _inputs(seed)
        eager_out, eager_grads = _grads(model, model, args)
        comp_out, comp_grads = _grads(model, compiled, args)
        torch.testing.assert_close(comp_out, eager_out, rtol=1e-5, atol=1e-6)
        for g_comp, g_eager in zip(comp_grads, eager_grads, strict=True):
            if g_eager is None:  # log_exponent without the glossy term
                assert g_comp is None
            else:
                torch.testing.assert_close(g_comp, g_eager, rtol=1e-4, atol=1e-6)


def test_compile_fullgraph_every_op_matches_eager() -> None:
    torch.manual_seed(0)
    _check_compiled_matches_eager(EveryOp(glossy=False))


def test_compile_fullgraph_with_glossy_lookup_matches_eager() -> None:
    torch.manual_seed(0)
    _check_compiled_matches_eager(EveryOp(glossy=True))


class Blur(nn.Module):
    """What one would export: a module with the box filter, a table and a box lookup."""

    def __init__(self) -> None:
        super().__init__()
        self.blur = BoxFilter2d(2.0, learnable=True, per_channel=3)
        self.table = SAT(dtype=torch.float64)
        self.sample = BoxSample()

    def forward(self, x: torch.Tensor, grid: torch.Tensor, half: torch.Tensor) -> torch.Tensor:
        return self.sample(self.table(self.blur(x)), grid, half)


def test_export_module_using_the_ops() -> None:
    torch.manual_seed(0)
    model = Blur().eval()
    n, h, w, ho, wo = (torch.export.Dim(name) for name in ("N", "H", "W", "Ho", "Wo"))
    # Batch, image and output sizes left free, as a user would export it.
    dynamic = ({0: n, 2: h, 3: w}, {0: n, 1: ho, 2: wo}, {0: n, 1: ho, 2: wo})
    exported = torch.export.export(model, _inputs(40)[:3], dynamic_shapes=dynamic)
    graph = str(exported.graph)
    for op in ("torchsat.box_filter", "torchsat.sat", "torchsat.box_sample"):
        assert op in graph, f"{op} missing from the exported graph:\n{graph}"
    # The learnable radius is a parameter of the exported program, not a baked-in constant.
    assert "blur.raw_radius" in exported.state_dict

    # Other sizes than the example inputs, and a save/load round trip (loading needs torchsat
    # imported, which registers the ops).
    buffer = io.BytesIO()
    torch.export.save(exported, buffer)
    buffer.seek(0)
    loaded = torch.export.load(buffer)
    x = rand(3, 3, 11, 27, seed=51, dtype=torch.float32)
    grid = 2 * rand(3, 2, 6, 2, seed=52, dtype=torch.float32) - 1
    half = 0.3 * rand(3, 2, 6, 2, seed=53, dtype=torch.float32)
    for program in (exported, loaded):
        torch.testing.assert_close(program.module()(x, grid, half), model(x, grid, half), rtol=0, atol=0)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float32, torch.float64])
def test_box_filter2d_every_input_dtype(dtype: torch.dtype) -> None:
    # The radius stays float64 (fixed) / float32 (learnable) whatever the input dtype.
    x = rand(2, 3, 7, 9, seed=60).to(dtype)
    for module in (BoxFilter2d(1.75), BoxFilter2d((0.5, 2.25), learnable=True, per_channel=3)):
        out = module(x)
        assert out.dtype == dtype and out.shape == x.shape
        radius = module.radius.detach()
        r = radius.view(3, 1, 1, 2) if radius.dim() == 2 else radius
        ref = torchsat.box_filter(x, (r[..., 0], r[..., 1]) if radius.dim() == 2 else r)
        torch.testing.assert_close(out, ref, rtol=0, atol=0)
