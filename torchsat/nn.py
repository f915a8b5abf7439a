"""``nn.Module`` twins of torchsat's functional ops.

* :class:`BoxFilter2d` wraps :func:`torchsat.box_filter`: a spatially varying box filter whose radius
  can be fixed, learnable (one scalar, or one per channel, optionally anisotropic), or a per-pixel map
  passed to :meth:`BoxFilter2d.forward`. In the spirit of box convolutions (Burkov & Lempitsky,
  NeurIPS 2018): the box size is a trainable parameter, and every box costs four table reads whatever
  its size.
* :class:`SAT` wraps :func:`torchsat.sat` (the padded summed-area table).
* :class:`BoxSample` wraps :func:`torchsat.box_sample` (box means at arbitrary centres, read from a
  table).
* :class:`GuidedFilter` wraps :func:`torchsat.guided_filter`, with an optionally learnable radius
  and ``eps``.
* :class:`BoxConv2d` is a box-convolution layer (Burkov & Lempitsky): ``num_filters`` learnable
  boxes per input channel, computed by :func:`box_conv2d` (both defined in ``torchsat._box_conv``).

The modules hold no state besides their learnable or fixed parameters (radius, ``eps``, box
edges); they exist so that the ops compose with ``nn.Sequential``, ``state_dict``, ``.to()``,
``DistributedDataParallel`` and ``torch.compile`` like any other layer.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

import torchsat
from torchsat import _checks
from torchsat._box_conv import BoxConv2d, box_conv2d

__all__ = ["SAT", "BoxConv2d", "BoxFilter2d", "BoxSample", "GuidedFilter", "box_conv2d"]


RadiusLike = float | Tensor | tuple[float | Tensor, float | Tensor]


def _inverse_softplus(value: Tensor) -> Tensor:
    """``softplus^{-1}(v) = log(exp(v) - 1) = v + log(1 - exp(-v))``, stable for large ``v``."""
    return value + torch.log(-torch.expm1(-value))


def _format_values(values: Tensor) -> str:
    """Short text for a radius tensor: ``1.5``, ``[1, 2.5]`` or ``[[1, 2], [3, 4]]`` (long lists elided)."""
    if values.dim() == 0:
        return f"{values.item():.4g}"
    items = [_format_values(v) for v in values.detach()]
    if len(items) > 8:
        items = items[:4] + ["..."] + items[-2:]
    return "[" + ", ".join(items) + "]"


class BoxFilter2d(nn.Module):
    r"""Spatially varying box filter with a fixed or learnable radius (twin of :func:`torchsat.box_filter`).

    Every pixel is replaced by the mean of the image over the box
    :math:`[x - r_x, x + r_x] \times [y - r_y, y + r_y]` around its centre, with real-valued radii:
    ``r = 0.5`` is the pixel itself, ``r = k + 0.5`` the :math:`(2k+1)^2` box, fractional radii cover
    the border pixels partially, ``r = 0`` returns the pixel. The cost per pixel does not depend on
    the radius.

    The radius stored in the module is either

    * fixed (``learnable=False``): a float64 buffer ``fixed_radius`` (so ``BoxFilter2d(r)`` filters
      exactly like ``box_filter(x, r)``), moved by ``.to()`` and saved in the ``state_dict``;
    * learnable (``learnable=True``): a parameter ``raw_radius`` with
      :math:`r = \operatorname{softplus}(\text{raw}) = \log(1 + e^{\text{raw}})`, so the radius is
      >= 0 whatever the optimiser does (> 0 unless ``raw`` falls below about -100, where softplus
      underflows to 0) and its derivative :math:`\sigma(\text{raw})` is nonzero, unlike a clamp,
      which would freeze a radius that reached 0. ``raw_radius`` is initialised with
      :math:`\operatorname{softplus}^{-1}(r_0) = r_0 + \log(1 - e^{-r_0})`, so the initial radius is
      ``r0`` up to rounding; ``r0`` must therefore be > 0.

    Its shape is ``()`` (one isotropic radius), ``(2,)`` (one ``(ry, rx)`` pair), ``(C,)`` (one
    isotropic radius per channel, ``per_channel=C``) or ``(C, 2)`` (a pair per channel). A radius
    passed to :meth:`forward` (for example a per-pixel map) overrides the stored one for that call.

    Args:
        radius: initial radius in pixels, a number or a pair ``(ry, rx)`` (anisotropic); every value
            finite and >= 0 (> 0 when learnable).
        learnable: make the radius a trainable parameter (softplus parametrisation, see above).
        per_channel: number of channels ``C`` for one radius per channel (initialised to ``radius``);
            ``None`` for one radius shared by all channels. The input then needs ``C`` channels at
            dim -3.
        border: border handling of :func:`torchsat.box_filter`: ``"zeros"``, ``"normalize"``,
            ``"replicate"``, ``"reflect"``, ``"symmetric"`` or ``"circular"`` (aliases ``"zero"``,
            ``"wrap"``; stored by its canonical name).
        table_dtype: passed to :func:`torchsat.box_filter` (``None``: its default float64 table).
        offset: passed to :func:`torchsat.box_filter` (``None``, a float or ``"mean"``).

    Shape:
        - Input: :math:`(N, C, H, W)` or :math:`(..., H, W)` (:math:`(..., C, H, W)` with
          ``per_channel``), floating point.
        - Output: same shape and dtype as the input.

    Example:
        >>> import torch
        >>> from torchsat.nn import BoxFilter2d
        >>> blur = BoxFilter2d(1.5)
        >>> blur
        BoxFilter2d(radius=1.5, border='normalize')
        >>> x = torch.rand(2, 3, 16, 16)
        >>> blur(x).shape
        torch.Size([2, 3, 16, 16])
        >>> torch.allclose(blur(torch.ones(1, 1, 5, 5)), torch.ones(1, 1, 5, 5))
        True
        >>> learned = BoxFilter2d(2.0, learnable=True, per_channel=3)
        >>> learned
        BoxFilter2d(radius=[2, 2, 2], learnable=True, per_channel=3, border='normalize')
        >>> learned(x).mean().backward()
        >>> learned.raw_radius.grad.shape
        torch.Size([3])
        >>> radius_map = torch.linspace(0, 4, 16).expand(2, 3, 16, 16)  # per pixel, overrides
        >>> blur(x, radius_map).shape
        torch.Size([2, 3, 16, 16])

    Note:
        The cost of :func:`torchsat.box_filter`: O(1) per pixel for any radius; a learnable radius
        adds the softplus and a reduction of the radius gradient to the parameter's shape.
    """

    fixed_radius: Tensor

    def __init__(
        self,
        radius: float | Sequence[float] = 1.0,
        *,
        learnable: bool = False,
        per_channel: int | None = None,
        border: str = "normalize",
        table_dtype: torch.dtype | None = None,
        offset: float | str | None = None,
    ) -> None:
        super().__init__()
        fn = type(self).__name__
        if isinstance(radius, (str, bytes)) or radius is None:
            _checks.fail_type(fn, f"expected radius to be a number or a pair (ry, rx), but got {type(radius).__name__}")
        value = torch.as_tensor(radius, dtype=torch.float64).detach().clone()
        if value.dim() > 1 or (value.dim() == 1 and value.numel() != 2):
            _checks.fail(fn, f"expected radius as a number or a pair (ry, rx), but got shape {tuple(value.shape)}")
        if not bool(torch.isfinite(value).all()) or bool((value < 0).any()):
            _checks.fail(fn, f"expected radius to be finite and >= 0, but got {radius!r}")
        if learnable and bool((value <= 0).any()):
            _checks.fail(fn, f"expected radius > 0 when learnable (softplus parametrisation), but got {radius!r}")
        if per_channel is not None:
            _checks.count(per_channel, "per_channel", fn, what="None or an int")
            value = value.expand(per_channel, *value.shape).clone()
        if offset is not None and not isinstance(offset, (int, float, str)):
            _checks.fail_type(fn, f"expected offset to be None, a number or 'mean', but got {type(offset).__name__}")
        self.border = _checks.border(border, fn)
        self.learnable = bool(learnable)
        self.per_channel = per_channel
        self.anisotropic = value.dim() == (2 if per_channel is not None else 1)
        self.table_dtype = table_dtype
        self.offset = offset
        if self.learnable:  # a parameter in the default dtype, like any other layer's
            self.raw_radius = nn.Parameter(_inverse_softplus(value).to(torch.get_default_dtype()))
        else:
            self.register_buffer("fixed_radius", value)

    @property
    def radius(self) -> Tensor:
        """The stored radius in pixels (``softplus(raw_radius)`` when learnable), differentiable."""
        if self.learnable:
            return F.softplus(self.raw_radius)
        return self.fixed_radius

    def _stored_radius(self, input: Tensor) -> RadiusLike:
        r = self.radius
        if self.per_channel is not None:
            channels = input.shape[-3] if input.dim() >= 3 else None
            if channels != self.per_channel:
                _checks.fail(
                    f"BoxFilter2d(per_channel={self.per_channel})",
                    f"expected input of shape (..., {self.per_channel}, H, W), but got {tuple(input.shape)}",
                )
            # (C,) -> (C, 1, 1) and (C, 2) -> (C, 1, 1, 2): broadcast over (..., C, H, W).
            r = r.reshape(self.per_channel, 1, 1, *r.shape[1:])
        if self.anisotropic:
            return (r[..., 0], r[..., 1])
        return r

    def forward(self, input: Tensor, radius: RadiusLike | None = None) -> Tensor:
        """Filter ``input`` with the stored radius, or with ``radius`` when given.

        Args:
            input: image batch of shape :math:`(N, C, H, W)` or :math:`(..., H, W)`, floating point.
            radius: optional override, anything :func:`torchsat.box_filter` accepts: a number, a pair
                ``(ry, rx)``, a tensor broadcastable to ``input.shape`` (a per-pixel map), or a pair of
                such tensors. The stored radius is ignored for this call.

        Returns:
            The filtered image, same shape and dtype as ``input``.
        """
        r = self._stored_radius(input) if radius is None else radius
        return torchsat.box_filter(
            input, r, border=self.border, table_dtype=self.table_dtype, value_offset=self.offset
        )

    def extra_repr(self) -> str:
        """Radius (current value), learnability, channels and border, as shown by ``repr``."""
        parts = [f"radius={_format_values(self.radius)}"]
        if self.learnable:
            parts.append("learnable=True")
        if self.per_channel is not None:
            parts.append(f"per_channel={self.per_channel}")
        parts.append(f"border={self.border!r}")
        if self.table_dtype is not None:
            parts.append(f"table_dtype={self.table_dtype}")
        if self.offset is not None:
            parts.append(f"offset={self.offset!r}")
        return ", ".join(parts)


class SAT(nn.Module):
    r"""Padded summed-area table (twin of :func:`torchsat.sat`).

    .. math:: S[..., i, j] = \sum_{i' < i,\ j' < j} x[..., i', j'],

    with a zero first row and column, so that any box sum is four reads.

    Args:
        dtype: optional wider output dtype (for example ``torch.float64``); ``None`` keeps
            :func:`torchsat.sat`'s default (float32/float64 stay, half types give float32, integer and
            bool inputs give int64).
        algorithm: ``"auto"`` (work-efficient SIMD scan) or ``"doubling"`` (the paper's recursive
            doubling).

    Shape:
        - Input: :math:`(..., H, W)`.
        - Output: :math:`(..., H + 1, W + 1)`.

    Example:
        >>> import torch
        >>> from torchsat.nn import SAT
        >>> table = SAT(dtype=torch.float64)
        >>> table
        SAT(dtype=torch.float64, algorithm='auto')
        >>> x = torch.arange(6.0).reshape(2, 3)
        >>> table(x)
        tensor([[ 0.,  0.,  0.,  0.],
                [ 0.,  0.,  1.,  3.],
                [ 0.,  3.,  8., 15.]], dtype=torch.float64)

    Note:
        The cost of :func:`torchsat.sat`: one read of the input and one write of the table.
    """

    def __init__(self, dtype: torch.dtype | None = None, algorithm: str = "auto") -> None:
        super().__init__()
        if dtype is not None and not isinstance(dtype, torch.dtype):
            _checks.fail_type("SAT", f"expected dtype to be None or a torch.dtype, but got {type(dtype).__name__}")
        _checks.algorithm(algorithm, "SAT")
        self.dtype = dtype
        self.algorithm = algorithm

    def forward(self, input: Tensor) -> Tensor:
        """Return the padded summed-area table of ``input`` (shape ``(..., H + 1, W + 1)``).

        Args:
            input: tensor of shape :math:`(..., H, W)`.

        Returns:
            The table, of shape :math:`(..., H + 1, W + 1)`.
        """
        return torchsat.sat(input, dtype=self.dtype, algorithm=self.algorithm)

    def extra_repr(self) -> str:
        """Output dtype and algorithm, as shown by ``repr``."""
        return f"dtype={self.dtype}, algorithm={self.algorithm!r}"


class BoxSample(nn.Module):
    r"""Box means at arbitrary centres, read from a summed-area table (twin of :func:`torchsat.box_sample`).

    Like :func:`torch.nn.functional.grid_sample` (``align_corners=False``), but each output averages
    the image over an axis-aligned box of half size ``half_size`` around its grid point instead of
    interpolating one point: the paper's glossy lookup primitive.

    Args:
        border: ``"zeros"``, ``"normalize"``, ``"replicate"``, ``"reflect"``, ``"symmetric"`` or
            ``"circular"`` (see :func:`torchsat.box_filter`).

    Shape:
        - table: :math:`(N, C, H + 1, W + 1)`, float32/float64, from :func:`torchsat.sat`.
        - grid: :math:`(N, H_o, W_o, 2)`, box centres ``(x, y)`` in normalised coordinates; or
          :math:`(N, K, H_o, W_o, 2)` with :math:`K = C F`, per-channel grids (output channel
          ``k`` reads table channel ``k // F``). Batch size ``N`` or 1.
        - half_size: broadcastable to :math:`(N, [K,] H_o, W_o, 2)`, half width and half height in
          the same normalised units (``half_size_x * W / 2`` pixels).
        - Output: :math:`(N, C, H_o, W_o)` (:math:`(N, K, H_o, W_o)` with per-channel grids),
          dtype of the table.

    Example:
        >>> import torch
        >>> import torchsat
        >>> from torchsat.nn import BoxSample
        >>> sample = BoxSample(border="zeros")
        >>> sample
        BoxSample(border='zeros')
        >>> image = torch.arange(16.0).reshape(1, 1, 4, 4)
        >>> table = torchsat.sat(image)
        >>> centre = torch.zeros(1, 1, 1, 2)  # the image centre
        >>> sample(table, centre, torch.ones(2)).item()  # the whole image: its mean
        7.5
        >>> sample(table, centre, torch.full((2,), 0.5)).item()  # the 2 x 2 middle box
        7.5

    Note:
        The cost of :func:`torchsat.box_sample`: O(1) per box whatever its size.
    """

    def __init__(self, border: str = "zeros") -> None:
        super().__init__()
        self.border = _checks.border(border, type(self).__name__)

    def forward(self, table: Tensor, grid: Tensor, half_size: Tensor) -> Tensor:
        """Return the box means of the image whose table is ``table``, at ``grid`` with ``half_size``.

        Args:
            table: padded summed-area table :math:`(N, C, H + 1, W + 1)` from :func:`torchsat.sat`.
            grid: box centres :math:`(N, H_o, W_o, 2)` as ``(x, y)`` in ``[-1, 1]`` units.
            half_size: half sizes broadcastable to :math:`(N, H_o, W_o, 2)`, same units.

        Returns:
            Box means of shape :math:`(N, C, H_o, W_o)`.
        """
        return torchsat.box_sample(table, grid, half_size, border=self.border)

    def extra_repr(self) -> str:
        """Border mode, as shown by ``repr``."""
        return f"border={self.border!r}"


class GuidedFilter(nn.Module):
    r"""Edge-preserving smoothing steered by a guide image (twin of :func:`torchsat.guided_filter`).

    Args:
        radius: window radius in pixels (He et al.'s ``r``: ``2 r + 1`` pixels), a number >= 0.
        eps: regularisation, a number > 0.
        learnable: make ``radius`` and ``eps`` trainable (softplus parametrisation: both stay
            positive; ``radius`` must then be > 0).
        border: any :func:`torchsat.box_filter` border.
        subsample: the fast guided filter's factor (1: exact).

    Shape:
        - guide: :math:`(N, C_g, H, W)`
        - input: :math:`(N, C, H, W)`
        - Output: :math:`(N, C, H, W)`

    Example:
        >>> import torch
        >>> from torchsat.nn import GuidedFilter
        >>> gf = GuidedFilter(4, 1e-2, learnable=True)
        >>> gf
        GuidedFilter(radius=4.0, eps=0.01, learnable=True, border='reflect')
        >>> img = torch.rand(1, 3, 16, 16)
        >>> gf(img, img).sum().backward()
        >>> gf.raw_radius.grad is not None and gf.raw_eps.grad is not None
        True

    Note:
        The cost of :func:`torchsat.guided_filter`: O(1) per pixel for any radius; a learnable
        radius is a tensor, which takes the composed filter (two box filters over stacked
        statistics, about 3 times the fused kernels' forward).
    """

    def __init__(
        self, radius: float, eps: float, *, learnable: bool = False, border: str = "reflect", subsample: int = 1
    ) -> None:
        super().__init__()
        _checks.number(radius, "radius", "GuidedFilter")
        _checks.number(eps, "eps", "GuidedFilter", positive=True)
        if learnable and radius <= 0:
            _checks.fail("GuidedFilter", "expected radius > 0 when learnable (softplus parametrisation)")
        self.border = _checks.border(border, type(self).__name__)
        self.subsample = subsample
        self.learnable = learnable
        if learnable:
            self.raw_radius = nn.Parameter(_inverse_softplus(torch.tensor(float(radius), dtype=torch.float64)))
            self.raw_eps = nn.Parameter(_inverse_softplus(torch.tensor(float(eps), dtype=torch.float64)))
        else:
            self.register_buffer("raw_radius", torch.tensor(float(radius), dtype=torch.float64))
            self.register_buffer("raw_eps", torch.tensor(float(eps), dtype=torch.float64))

    @property
    def radius(self) -> Tensor:
        """The current radius in pixels."""
        return F.softplus(self.raw_radius) if self.learnable else self.raw_radius

    @property
    def eps(self) -> Tensor:
        """The current regularisation."""
        return F.softplus(self.raw_eps) if self.learnable else self.raw_eps

    def forward(self, guide: Tensor, input: Tensor) -> Tensor:
        """Return :func:`torchsat.guided_filter` of ``input`` guided by ``guide``."""
        eps = self.eps.to(torch.promote_types(guide.dtype, input.dtype))
        return torchsat.guided_filter(guide, input, self.radius, eps, border=self.border, subsample=self.subsample)

    def extra_repr(self) -> str:
        """Radius, eps, learnability, border (and subsample), as shown by ``repr``."""
        parts = [f"radius={round(float(self.radius.detach()), 6)}", f"eps={round(float(self.eps.detach()), 9)}"]
        if self.learnable:
            parts.append("learnable=True")
        parts.append(f"border={self.border!r}")
        if self.subsample != 1:
            parts.append(f"subsample={self.subsample}")
        return ", ".join(parts)
