"""``nn.Module`` twins of the envmap functions: the equirectangular warp and the glossy renderer."""

from __future__ import annotations

import torch  # noqa: F401  (the doctests use it)
from torch import Tensor, nn

from torchsat import _checks
from torchsat.envmap._common import BOX_MIXTURES, DEFAULT_MARGIN, _check_margin
from torchsat.envmap.mapping import equirect_to_paraboloid
from torchsat.envmap.shading import render_glossy, roughness_to_exponent


class EquirectToParaboloid(nn.Module):
    """Warp an equirectangular environment to dual-paraboloid faces (twin of :func:`equirect_to_paraboloid`).

    Args:
        size: face resolution.
        margin: band beyond the unit disc.
        supersample: sub-samples per texel and axis.

    Shape:
        - Input: :math:`(N, C, H, 2H)`
        - Output: :math:`(N, 2, C, S, S)` with ``S = size``

    Example:
        >>> warp = EquirectToParaboloid(8)
        >>> warp
        EquirectToParaboloid(size=8, margin=0.25, supersample=2)
        >>> warp(torch.rand(1, 3, 8, 16)).shape
        torch.Size([1, 2, 3, 8, 8])

    Note:
        The cost of :func:`equirect_to_paraboloid`: ``2 S² supersample²`` bilinear samples.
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
    """Render glossy reflections from normals and an exponent or a roughness (twin of :func:`render_glossy`).

    Args:
        margin: the margin of the faces it will be given.
        roughness_model: ``None`` (``forward`` takes Phong exponents), ``"beckmann"`` or ``"ggx"``
            (``forward`` takes a roughness α, converted by :func:`roughness_to_exponent`).
        cutoff: GGX cutoff for :func:`roughness_to_exponent`.
        boxes: boxes per lookup (see :func:`glossy_lookup`).

    Shape:
        - faces: :math:`(N, 2, C, S, S)`
        - normals: :math:`(N, H, W, 3)`; view_dirs broadcastable to it
        - glossiness: broadcastable to :math:`(N, H, W)`
        - Output: :math:`(N, C, H, W)`

    Example:
        >>> renderer = GlossyRenderer(roughness_model="ggx")
        >>> renderer
        GlossyRenderer(margin=0.25, roughness_model='ggx', cutoff=0.9, boxes=1)
        >>> faces = torch.rand(1, 2, 3, 16, 16)
        >>> normals = torch.randn(1, 4, 4, 3)
        >>> renderer(faces, normals, torch.tensor([0.0, 0.0, -1.0]), torch.full((1, 4, 4), 0.2)).shape
        torch.Size([1, 3, 4, 4])

    Note:
        The cost of :func:`render_glossy` (one operator call per frame), plus an elementwise
        roughness conversion.
    """

    def __init__(
        self,
        margin: float = DEFAULT_MARGIN,
        roughness_model: str | None = None,
        cutoff: float = 0.9,
        boxes: int = 1,
    ) -> None:
        super().__init__()
        fn = "GlossyRenderer"
        _checks.choice(roughness_model, (None, "beckmann", "ggx"), "roughness_model", fn)
        _checks.choice(boxes, tuple(BOX_MIXTURES), "boxes", fn)
        _check_margin(margin, fn)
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
