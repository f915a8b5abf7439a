"""Constants and argument checks shared by the envmap modules."""

from __future__ import annotations

import math
import reprlib

import torch
from torch import Tensor

from torchsat import _checks, _func

DEFAULT_MARGIN: float = 0.25
"""Default band beyond the unit disc stored on each face, in face units (faces cover ``[-1.25, 1.25]²``)."""


MAX_HALF_ANGLE: float = 1.2
"""Widest box half-angle in radians (exponents below ``3 / 1.2² - 2 ≈ 0.083`` all get this box)."""


_MIN_EXPONENT: float = 3.0 / MAX_HALF_ANGLE**2 - 2.0


MIN_BOX_TEXELS: float = 0.25
"""Smallest box half-width in face texels (mirror-like lobes read the <= 4 texels under it)."""


BOX_MIXTURES: dict[int, tuple[tuple[float, ...], tuple[float, ...]]] = {
    1: ((1.0,), (1.0,)),
    2: ((0.7, 1.197), (0.4529, 0.5471)),
    3: ((0.5986, 0.9, 1.2903), (0.2658, 0.3687, 0.3655)),
}
"""Concentric-box mixtures for ``glossy_lookup(boxes=K)``: half-width factors ``s_k`` and weights ``c_k``."""


KERNELS: tuple[str, ...] = ("tent", "box")
"""Kernels of :func:`~torchsat.envmap.glossy_lookup`: separable tents (second-order tables) or boxes."""


LOBES: tuple[str, ...] = ("phong", "ggx", "beckmann")
"""Lobes of :func:`~torchsat.envmap.glossy_lookup`: Phong (exponent ``n``), GGX and Beckmann (roughness ``α``)."""


DEFAULT_KERNEL: str = "tent"
"""The kernel :func:`~torchsat.envmap.glossy_lookup` uses by default (``docs/design/glossy.md``)."""


DEFAULT_TERMS: dict[tuple[str, str], int] = {
    ("phong", "tent"): 1,
    ("beckmann", "tent"): 1,
    ("ggx", "tent"): 3,
    ("phong", "box"): 1,
    ("beckmann", "box"): 1,
    ("ggx", "box"): 1,
}
"""Concentric kernels per lookup when ``boxes`` is not given, per (lobe, kernel): GGX's long tails need three tents."""


# Concentric kernels fitted by least squares against the exact lobe as it lands on a face (the
# weighted L2 distance ∫ (k - l)² / (l + 0.01 max l) dω of the normalised densities, over
# exponents 10, 30, 100, 1000 or roughnesses 0.05, 0.1, 0.2, 0.4 and lookups at z = 1 and 0.5;
# scripts/fit_glossy_kernels.py): (lobe, kernel, K) -> (cone half-angle factors, weights). The
# cone's base half-angle is sqrt(3 / (n + 2)), with n = 1 / (2 α²) - 1 / 2 for a roughness.
KERNEL_FITS: dict[tuple[str, str, int], tuple[tuple[float, ...], tuple[float, ...]]] = {
    ("phong", "tent", 1): ((1.3702,), (1.0,)),
    ("phong", "tent", 2): ((1.1696, 1.6979), (0.5916, 0.4084)),
    ("phong", "tent", 3): ((1.0922, 1.4291, 1.8603), (0.3832, 0.4079, 0.2089)),
    ("ggx", "tent", 1): ((1.443,), (1.0,)),
    ("ggx", "tent", 2): ((1.0443, 2.2719), (0.5147, 0.4853)),
    ("ggx", "tent", 3): ((0.8689, 1.5156, 2.8687), (0.2951, 0.4161, 0.2888)),
    ("ggx", "box", 1): ((0.9331,), (1.0,)),
    ("ggx", "box", 2): ((0.6875, 1.3336), (0.5137, 0.4863)),
    ("ggx", "box", 3): ((0.5712, 1.0168, 1.8644), (0.3298, 0.39, 0.2802)),
    ("beckmann", "tent", 1): ((1.3582,), (1.0,)),
    ("beckmann", "tent", 2): ((1.1368, 1.6189), (0.5054, 0.4946)),
    ("beckmann", "tent", 3): ((1.0991, 1.49, 1.9428), (0.4218, 0.4431, 0.1351)),
    ("beckmann", "box", 1): ((0.8865,), (1.0,)),
    ("beckmann", "box", 2): ((0.7156, 1.118), (0.5203, 0.4797)),
    ("beckmann", "box", 3): ((0.6523, 1.0362, 1.3679), (0.4062, 0.4017, 0.1921)),
    ("phong", "box", 1): BOX_MIXTURES[1],
    ("phong", "box", 2): BOX_MIXTURES[2],
    ("phong", "box", 3): BOX_MIXTURES[3],
}
"""Fitted concentric kernels: ``(lobe, kernel, K) -> (half-angle factors s_k, weights c_k)``.

Phong boxes keep :data:`BOX_MIXTURES` (one box is the paper's lookup)."""


_MIN_DEN: float = 0.05  # smallest |z_f| + cos(a) used for a box (only off-band lookups get less)


def _check_floating(name: str, x: Tensor, fn: str) -> None:
    _checks.floating(x, name, fn)


def _shape(x: Tensor) -> list[int]:
    return list(x.shape)


def _check_directions(name: str, d: Tensor, fn: str, min_ndim: int = 1) -> None:
    _checks.floating(d, name, fn)
    if d.ndim < min_ndim or d.shape[-1] != 3:
        want = "(..., 3)" if min_ndim <= 1 else "(N, ..., 3)"
        _checks.fail(fn, f"expected {name} of shape {want}, but got {_shape(d)}")


def _check_faces(faces: Tensor, fn: str) -> None:
    _checks.floating(faces, "faces", fn)
    if faces.ndim != 5 or faces.shape[1] != 2 or faces.shape[-1] != faces.shape[-2]:
        _checks.fail(fn, f"expected faces of shape (N, 2, C, S, S), but got {_shape(faces)}")
    if faces.shape[-1] < 1 or faces.shape[2] < 1:
        _checks.fail(fn, f"expected faces of shape (N, 2, C, S, S) with C >= 1 and S >= 1, but got {_shape(faces)}")


def _check_margin(margin: float, fn: str) -> float:
    if isinstance(margin, (str, bytes)):
        _checks.fail_type(fn, f"expected margin to be a finite number >= 0, but got {type(margin).__name__}")
    try:
        value = float(margin)
    except (TypeError, ValueError):
        _checks.fail_type(fn, f"expected margin to be a finite number >= 0, but got {type(margin).__name__}")
    if not math.isfinite(value) or value < 0:
        _checks.fail(fn, f"expected margin to be a finite number >= 0, but got {value}")
    return 1.0 + value


def _check_equirect(equirect: Tensor, fn: str) -> None:
    _checks.floating(equirect, "equirect", fn)
    if equirect.ndim != 4 or equirect.shape[-1] != 2 * equirect.shape[-2] or equirect.shape[-2] < 1:
        _checks.fail(fn, f"expected equirect of shape (N, C, H, 2H) with H >= 1, but got {_shape(equirect)}")


def _checking_values(x: Tensor) -> bool:
    """Whether to run the data-dependent checks of ``x``: not while compiling, not on meta tensors."""
    return not torch.compiler.is_compiling() and x.device.type != "meta"


def _check_same_device(name_a: str, a: Tensor, name_b: str, b: Tensor, fn: str) -> None:
    _checks.same_device(b, name_b, a, name_a, fn)


def _check_finite_directions(name: str, d: Tensor, fn: str) -> None:
    # zero-length directions are accepted (they look up a direction on the seam); NaN/Inf are not
    # one sum first: it is finite unless an entry is NaN/Inf (or the sum overflows: then look closer)
    # (under torch.func, the plain tensor: all vmapped samples at once)
    d = _func.plain(d)
    if _checking_values(d) and not bool(torch.isfinite(d.sum())) and not bool(torch.isfinite(d).all()):
        bad = int((~torch.isfinite(d)).any(-1).sum())
        _checks.fail(
            fn,
            f"expected {name} to be finite, but it contains NaN or Inf (in {bad} of the {d[..., 0].numel()} "
            f"directions of shape {_shape(d)})",
        )


def _as_exponent(exponent: Tensor | float, fn: str, dtype: torch.dtype | None = None, device=None) -> Tensor:
    """``exponent`` as a floating tensor (of ``dtype`` and on ``device`` when given), checked ``>= 0``."""
    if isinstance(exponent, Tensor):
        if exponent.is_complex():
            _checks.fail(fn, f"expected exponent to be a real tensor, but got {exponent.dtype}")
        n = exponent
    else:
        if isinstance(exponent, (str, bytes)):
            _checks.fail_type(
                fn, f"expected exponent to be a number or a tensor, but got {type(exponent).__name__} {exponent!r}"
            )
        try:
            n = torch.as_tensor(exponent, dtype=dtype, device=device)
        except (TypeError, ValueError, RuntimeError):
            _checks.fail_type(
                fn,
                f"expected exponent to be a number or a tensor, but got {type(exponent).__name__} "
                f"{reprlib.repr(exponent)}",
            )
        if n.is_complex():
            _checks.fail_type(fn, f"expected exponent to be a real number, but got {exponent!r}")
    if dtype is None:
        dtype = n.dtype if n.is_floating_point() else torch.get_default_dtype()
    n = n.to(device=device if device is not None else n.device, dtype=dtype)
    if _checking_values(n):
        bad = ~(_func.plain(n) >= 0)
        if bool(bad.any()):
            first = _func.plain(n)[bad].flatten()[0].item()
            _checks.fail(fn, f"expected exponent to be >= 0 and not NaN everywhere, but got {first}")
    return n


def _exponent_tensor(exponent: Tensor | float, batch_shape: torch.Size, like: Tensor, fn: str) -> Tensor:
    n = _as_exponent(exponent, fn, like.dtype, like.device)
    try:
        return torch.broadcast_to(n, batch_shape)
    except RuntimeError:
        _checks.fail(
            fn, f"expected exponent broadcastable to the direction shape {list(batch_shape)}, but got shape {_shape(n)}"
        )


def _check_boxes(boxes: int | None, fn: str) -> None:
    if boxes is not None and boxes not in BOX_MIXTURES:
        _checks.fail(fn, f"expected boxes to be None or one of {', '.join(map(str, BOX_MIXTURES))}, but got {boxes!r}")


def _checked_lookup_args(
    faces: Tensor,
    directions: Tensor,
    exponent: Tensor | float,
    margin: float,
    boxes: int | None,
    name: str,
    fn: str,
    finite_checked: bool = False,
) -> Tensor:
    """The checks of :func:`glossy_lookup`'s arguments; returns the exponents broadcast to the lookups."""
    _check_faces(faces, fn)
    _check_margin(margin, fn)
    _check_directions(name, directions, fn, min_ndim=2)
    _check_same_device("faces", faces, name, directions, fn)
    _split_batch(faces.shape[0], directions, fn, name)
    _check_boxes(boxes, fn)
    if not finite_checked:
        _check_finite_directions(name, directions, fn)
    return _exponent_tensor(exponent, directions.shape[:-1], directions, fn)


def _split_batch(faces_n: int, directions: Tensor, fn: str, name: str = "directions") -> None:
    if directions.ndim < 2 or directions.shape[0] != faces_n:
        _checks.fail(
            fn,
            f"expected {name} of shape (N, ..., 3) with N = {faces_n} (the batch of the environment), "
            f"but got {_shape(directions)}",
        )


def _check_kernel(kernel: str, lobe: str, fn: str) -> None:
    _checks.choice(kernel, KERNELS, "kernel", fn)
    _checks.choice(lobe, LOBES, "lobe", fn)


def _kernel_terms(kernel: str, lobe: str, boxes: int | None) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """The fitted half-angle factors and weights of ``boxes`` concentric kernels (checked arguments)."""
    return KERNEL_FITS[(lobe, kernel, DEFAULT_TERMS[(lobe, kernel)] if boxes is None else int(boxes))]


def _roughness_exponent(exponent, roughness, lobe: str, like: Tensor, fn: str):
    """The exponent the lookup uses: ``exponent`` (Phong) or ``1 / (2 α²) - 1 / 2`` of a roughness α."""
    if lobe == "phong":
        if roughness is not None:
            _checks.fail(fn, "expected exponent for lobe='phong', but got roughness (for lobe='ggx' or 'beckmann')")
        if exponent is None:
            _checks.fail(fn, "expected exponent for lobe='phong', but got none")
        return exponent
    if exponent is not None:
        _checks.fail(
            fn, f"expected roughness for lobe={lobe!r}, but got exponent={reprlib.repr(exponent)} (it is for 'phong')"
        )
    if roughness is None:
        _checks.fail(fn, f"expected roughness for lobe={lobe!r}, but got none")
    a = _roughness_tensor(roughness, like, fn)
    return (0.5 / (a * a) - 0.5).clamp(min=0.0)


def _roughness_tensor(roughness, like: Tensor | None, fn: str, *, finite: bool = True) -> Tensor:
    """``roughness`` as a floating tensor (of ``like``'s dtype and device for a number), checked ``> 0``.

    With ``finite``, also checked finite (an infinite roughness is a lobe wider than the sphere).
    """
    name = "roughness"
    if isinstance(roughness, (str, bytes)):
        _checks.fail_type(
            fn, f"expected {name} to be a real number or tensor, but got {type(roughness).__name__} {roughness!r}"
        )
    if isinstance(roughness, Tensor) and roughness.is_complex():
        _checks.fail(fn, f"expected {name} to be a real tensor, but got {roughness.dtype}")
    floating = isinstance(like, Tensor) and like.is_floating_point()
    dtype = like.dtype if floating else torch.get_default_dtype()
    if isinstance(roughness, Tensor):
        a = roughness
    else:
        try:
            if like is None:  # a number or an array as it is (an array keeps its dtype)
                a = torch.as_tensor(roughness)
            else:
                a = torch.as_tensor(roughness, dtype=dtype, device=like.device if floating else None)
        except (TypeError, ValueError, RuntimeError):
            _checks.fail_type(
                fn, f"expected {name} to be a real number or tensor, but got {type(roughness).__name__} "
                f"{reprlib.repr(roughness)}"
            )
    if not a.is_floating_point():
        a = a.to(dtype)
    if _checking_values(a):
        plain = _func.plain(a)
        bad = ~(plain > 0) | ~torch.isfinite(plain) if finite else ~(plain > 0)
        if bool(bad.any()):
            want = "finite and > 0" if finite else "> 0"
            _checks.fail(fn, f"expected {name} to be {want} everywhere, but got {plain[bad].flatten()[0].item()}")
    return a
