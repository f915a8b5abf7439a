"""torchsat.guided_filter and nn.GuidedFilter against kornia.filters.guided_blur and a direct
transcription of He et al.'s equations (float64 box means of reference.box_filter_ref, a
per-pixel numpy solve)."""

from __future__ import annotations

import kornia
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from reference import box_filter_ref
from test_borders import KORNIA

import torchsat


def guided_ref(guide: torch.Tensor, p: torch.Tensor, r, eps: float, border: str) -> torch.Tensor:
    """He et al., Algorithm 1 (gray) / eq. (19)-(21) (colour), one pixel at a time in float64."""
    I, P = guide.double(), p.double()  # noqa: E741 (the paper's names)
    n, cg, h, w = I.shape
    c = P.shape[1]
    rr = (torch.as_tensor(r, dtype=torch.float64) + 0.5).expand(n, 1, h, w)

    def mean(x: torch.Tensor) -> torch.Tensor:
        return box_filter_ref(x, rr.expand_as(x), rr.expand_as(x), border)

    mI, mP = mean(I), mean(P)
    a = torch.empty(n, cg, c, h, w, dtype=torch.float64)
    b = torch.empty(n, c, h, w, dtype=torch.float64)
    corr_ii = torch.stack([mean(I[:, i : i + 1] * I[:, j : j + 1])[:, 0] for i in range(cg) for j in range(cg)], 1)
    corr_ip = torch.stack([mean(I[:, i : i + 1] * P[:, k : k + 1])[:, 0] for i in range(cg) for k in range(c)], 1)
    for bn in range(n):
        for y in range(h):
            for x in range(w):
                mi = mI[bn, :, y, x].numpy()
                mp = mP[bn, :, y, x].numpy()
                sigma = corr_ii[bn, :, y, x].numpy().reshape(cg, cg) - np.outer(mi, mi)
                cov = corr_ip[bn, :, y, x].numpy().reshape(cg, c) - np.outer(mi, mp)
                ak = np.linalg.solve(sigma + eps * np.eye(cg), cov)
                a[bn, :, :, y, x] = torch.from_numpy(ak)
                b[bn, :, y, x] = torch.from_numpy(mp - mi @ ak)
    ma = torch.stack([mean(a[:, i, k : k + 1])[:, 0] for i in range(cg) for k in range(c)], 1).unflatten(1, (cg, c))
    mb = mean(b)
    return (ma * I.unsqueeze(2)).sum(1) + mb


@pytest.mark.parametrize("border", list(KORNIA))
@pytest.mark.parametrize("cg, c", [(1, 1), (1, 3), (3, 3), (3, 1), (2, 2)], ids=str)
@pytest.mark.parametrize("k", [3, 5, 9])
def test_kornia_guided_blur(border: str, cg: int, c: int, k: int, gen: torch.Generator) -> None:
    guide = torch.rand(2, cg, 11, 13, generator=gen, dtype=torch.float64)
    x = torch.rand(2, c, 11, 13, generator=gen, dtype=torch.float64)
    eps = 1e-2
    ref = kornia.filters.guided_blur(guide, x, k, eps, border_type=KORNIA[border])
    out = torchsat.guided_filter(guide, x, (k - 1) / 2, eps, border=border)
    torch.testing.assert_close(out, ref, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("cg", [1, 3])
def test_guide_is_input_matches_kornia(cg: int, gen: torch.Generator) -> None:
    x = torch.rand(1, cg, 9, 10, generator=gen, dtype=torch.float64)
    eps = torch.tensor([1e-3], dtype=torch.float64)
    ref = kornia.filters.guided_blur(x, x, 5, eps)
    torch.testing.assert_close(torchsat.guided_filter(x, x, 2, eps), ref, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("border", ["reflect", "normalize", "symmetric"])
@pytest.mark.parametrize("cg, c", [(1, 2), (3, 2)], ids=str)
def test_paper_equations_with_a_radius_map(border: str, cg: int, c: int, gen: torch.Generator) -> None:
    guide = torch.rand(1, cg, 6, 7, generator=gen, dtype=torch.float64)
    x = torch.rand(1, c, 6, 7, generator=gen, dtype=torch.float64)
    r = torch.rand(1, 1, 6, 7, generator=gen, dtype=torch.float64) * 3
    out = torchsat.guided_filter(guide, x, r, 5e-3, border=border)
    torch.testing.assert_close(out, guided_ref(guide, x, r, 5e-3, border), rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("cg, c, subsample", [(3, 3, 1), (1, 2, 1), (2, 1, 1), (3, 1, 2)], ids=str)
def test_row_blocks_equal_one_call(cg: int, c: int, subsample: int, gen: torch.Generator) -> None:
    # Without gradients the pixelwise steps run in blocks of 2^16 // W rows (65 here, the last one
    # short); with gradients in one call. Same arithmetic, so the same result.
    guide = torch.rand(2, cg, 150, 1000, generator=gen, dtype=torch.float64)
    x = torch.rand(2, c, 150, 1000, generator=gen, dtype=torch.float64)
    radius = torch.rand(2, 1, 150, 1000, generator=gen, dtype=torch.float64) * 4
    eps = torch.tensor([1e-2, 1e-3], dtype=torch.float64)
    for r in (3, radius):
        blocks = torchsat.guided_filter(guide, x, r, eps, subsample=subsample)
        one = torchsat.guided_filter(guide.requires_grad_(), x, r, eps, subsample=subsample)
        guide.requires_grad_(False)
        torch.testing.assert_close(blocks, one.detach(), rtol=0, atol=1e-13)


def test_gradcheck_guide_input_eps_radius(gen: torch.Generator) -> None:
    guide = torch.rand(1, 3, 5, 6, generator=gen, dtype=torch.float64, requires_grad=True)
    x = torch.rand(1, 2, 5, 6, generator=gen, dtype=torch.float64, requires_grad=True)
    eps = torch.tensor([0.05], dtype=torch.float64, requires_grad=True)
    r = (torch.rand(1, 1, 5, 6, generator=gen, dtype=torch.float64) * 2 + 0.3).requires_grad_()
    assert torch.autograd.gradcheck(lambda g, p, e, rr: torchsat.guided_filter(g, p, rr, e), (guide, x, eps, r))
    gray = guide[:, :1].detach().clone().requires_grad_()
    assert torch.autograd.gradcheck(
        lambda g, p, e: torchsat.guided_filter(g, p, 1.5, e, border="zeros"), (gray, x, eps)
    )


def test_float32_error_at_float32_rounding(gen: torch.Generator) -> None:
    guide = torch.rand(1, 3, 64, 64, generator=gen)
    x = torch.rand(1, 3, 64, 64, generator=gen)
    out = torchsat.guided_filter(guide, x, 4, 1e-2)
    ref = torchsat.guided_filter(guide.double(), x.double(), 4, 1e-2)
    assert out.dtype == torch.float32
    err = float((out.double() - ref).abs().max())
    assert err < 2e-5, err  # inputs in [0, 1]; cov / (var + eps) amplifies float32 rounding by <= 1 / eps


def test_fast_variant(gen: torch.Generator) -> None:
    """subsample=s: a and b from average-pooled images (radius / s), bilinear upsampling; by hand."""
    guide = torch.rand(1, 1, 16, 12, generator=gen, dtype=torch.float64)
    x = torch.rand(1, 2, 16, 12, generator=gen, dtype=torch.float64)
    s, r, eps = 2, 3.0, 1e-2
    gs, xs = F.avg_pool2d(guide, s), F.avg_pool2d(x, s)
    rb = r / s + 0.5
    mi, mp = box_filter_ref(gs, rb, rb, "reflect"), box_filter_ref(xs, rb, rb, "reflect")
    var = box_filter_ref(gs * gs, rb, rb, "reflect") - mi * mi
    cov = box_filter_ref(gs * xs, rb, rb, "reflect") - mi * mp
    a = cov / (var + eps)
    b = mp - a * mi
    ma = F.interpolate(box_filter_ref(a, rb, rb, "reflect"), size=(16, 12), mode="bilinear", align_corners=False)
    mb = F.interpolate(box_filter_ref(b, rb, rb, "reflect"), size=(16, 12), mode="bilinear", align_corners=False)
    ref = ma * guide + mb
    torch.testing.assert_close(torchsat.guided_filter(guide, x, r, eps, subsample=s), ref, rtol=1e-12, atol=1e-12)


def test_edges_survive_and_noise_goes(gen: torch.Generator) -> None:
    step = torch.cat([torch.zeros(1, 1, 32, 16), torch.ones(1, 1, 32, 16)], -1).double()
    noisy = step + 0.05 * torch.randn(step.shape, generator=gen, dtype=torch.float64)
    out = torchsat.guided_filter(step, noisy, 4, 1e-3)
    assert float((out - step).abs().mean()) < 0.3 * float((noisy - step).abs().mean())


def test_errors() -> None:
    g = torch.rand(1, 1, 4, 4)
    with pytest.raises(RuntimeError, match=r"guided_filter\(\): expected guide of shape \(N, C, H, W\)"):
        torchsat.guided_filter(g[0], g, 1, 0.1)
    with pytest.raises(RuntimeError, match=r"expected guide and input with the same N, H and W"):
        torchsat.guided_filter(g, torch.rand(1, 1, 5, 4), 1, 0.1)
    with pytest.raises(RuntimeError, match=r"expected eps to be finite and > 0"):
        torchsat.guided_filter(g, g, 1, 0.0)
    with pytest.raises(RuntimeError, match=r"expected subsample to be an integer >= 1"):
        torchsat.guided_filter(g, g, 1, 0.1, subsample=0)
    radius = r"guided_filter\(\): expected radius to be a finite number >= 0, but got "
    with pytest.raises(RuntimeError, match=radius + "-2"):
        torchsat.guided_filter(g, g, -2, 0.1)
    with pytest.raises(RuntimeError, match=radius + "'2'"):
        torchsat.guided_filter(g, g, "2", 0.1)
    with pytest.raises(RuntimeError, match=r"box_filter\(\): expected radius_y to be finite and >= 0"):
        torchsat.guided_filter(g, g, torch.tensor(-2.0), 0.1)


def test_module(gen: torch.Generator) -> None:
    gf = torchsat.nn.GuidedFilter(2, 1e-2, border="replicate")
    assert repr(gf) == "GuidedFilter(radius=2.0, eps=0.01, border='replicate')"
    x = torch.rand(1, 3, 8, 9, generator=gen)
    torch.testing.assert_close(gf(x, x), torchsat.guided_filter(x, x, 2, 1e-2, border="replicate"))
    learn = torchsat.nn.GuidedFilter(2, 1e-2, learnable=True)
    opt = torch.optim.SGD(learn.parameters(), lr=0.1)
    loss = (learn(x, x) - x).square().mean()
    loss.backward()
    opt.step()
    assert float(learn.radius.detach()) != 2.0 and float(learn.eps.detach()) != 1e-2
    with pytest.raises(RuntimeError, match=r"GuidedFilter\(\): expected eps to be a finite number > 0"):
        torchsat.nn.GuidedFilter(2, -1.0)
    with pytest.raises(RuntimeError, match=r"GuidedFilter\(\): expected eps to be a finite number > 0, but got 0"):
        torchsat.nn.GuidedFilter(2, 0)
    radius = r"GuidedFilter\(\): expected radius to be a finite number >= 0, but got "
    with pytest.raises(RuntimeError, match=radius + "nan"):
        torchsat.nn.GuidedFilter(float("nan"), 1.0)
    with pytest.raises(RuntimeError, match=radius + "'2'"):
        torchsat.nn.GuidedFilter("2", 1.0)
    with pytest.raises(RuntimeError, match=r"GuidedFilter\(\): expected radius > 0 when learnable"):
        torchsat.nn.GuidedFilter(0, 1.0, learnable=True)
    with pytest.raises(RuntimeError, match=r"GuidedFilter\(\): border must be one of"):
        torchsat.nn.GuidedFilter(2, 1.0, border="mirror")
