"""Constants and argument checks shared by the envmap modules."""

from __future__ import annotations

import math
import reprlib

import torch
from torch import Tensor

from torchsat import _func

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


def _check_floating(name: str, x: Tensor) -> None:
    if not isinstance(x, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if not x.is_floating_point():
        raise TypeError(f"{name} must be a floating-point tensor, got dtype {x.dtype}")


def _check_directions(name: str, d: Tensor, min_ndim: int = 1) -> None:
    _check_floating(name, d)
    if d.ndim < min_ndim or d.shape[-1] != 3:
        want = "(..., 3)" if min_ndim <= 1 else "(N, ..., 3)"
        raise ValueError(f"{name} must have shape {want}, got {tuple(d.shape)}")


def _check_faces(faces: Tensor) -> None:
    _check_floating("faces", faces)
    if faces.ndim != 5 or faces.shape[1] != 2 or faces.shape[-1] != faces.shape[-2]:
        raise ValueError(f"faces must have shape (N, 2, C, S, S), got {tuple(faces.shape)}")
    if faces.shape[-1] < 1 or faces.shape[2] < 1:
        raise ValueError(f"faces must have C >= 1 and S >= 1, got {tuple(faces.shape)}")


def _check_margin(margin: float) -> float:
    margin = float(margin)
    if not math.isfinite(margin) or margin < 0:
        raise ValueError(f"margin must be a finite number >= 0, got {margin}")
    return 1.0 + margin


def _check_equirect(equirect: Tensor) -> None:
    _check_floating("equirect", equirect)
    if equirect.ndim != 4 or equirect.shape[-1] != 2 * equirect.shape[-2] or equirect.shape[-2] < 1:
        raise ValueError(f"equirect must have shape (N, C, H, 2H), got {tuple(equirect.shape)}")


def _checking_values(x: Tensor) -> bool:
    """Whether to run the data-dependent checks of ``x``: not while compiling, not on meta tensors."""
    return not torch.compiler.is_compiling() and x.device.type != "meta"


def _check_same_device(name_a: str, a: Tensor, name_b: str, b: Tensor) -> None:
    if a.device != b.device:
        raise ValueError(
            f"{name_a} and {name_b} must be on the same device, got {name_a} on {a.device} and {name_b} on {b.device}"
        )


def _check_finite_directions(name: str, d: Tensor) -> None:
    # zero-length directions are accepted (they look up a direction on the seam); NaN/Inf are not
    # one sum first: it is finite unless an entry is NaN/Inf (or the sum overflows: then look closer)
    # (under torch.func, the plain tensor: all vmapped samples at once)
    d = _func.plain(d)
    if _checking_values(d) and not bool(torch.isfinite(d.sum())) and not bool(torch.isfinite(d).all()):
        bad = int((~torch.isfinite(d)).any(-1).sum())
        raise ValueError(
            f"{name} must be finite (no NaN or Inf), got NaN or Inf in {bad} of the {d[..., 0].numel()} "
            f"directions of shape {tuple(d.shape)}"
        )


def _as_exponent(exponent: Tensor | float, dtype: torch.dtype | None = None, device=None) -> Tensor:
    """``exponent`` as a floating tensor (of ``dtype`` and on ``device`` when given), checked ``>= 0``."""
    if isinstance(exponent, Tensor):
        if exponent.is_complex():
            raise TypeError(f"exponent must be a real tensor, got dtype {exponent.dtype}")
        n = exponent
    else:
        if isinstance(exponent, (str, bytes)):
            raise TypeError(f"exponent must be a number or a tensor, got {type(exponent).__name__} {exponent!r}")
        try:
            n = torch.as_tensor(exponent, dtype=dtype, device=device)
        except (TypeError, ValueError, RuntimeError):
            raise TypeError(
                f"exponent must be a number or a tensor, got {type(exponent).__name__} {reprlib.repr(exponent)}"
            ) from None
        if n.is_complex():
            raise TypeError(f"exponent must be a real number, got {exponent!r}")
    if dtype is None:
        dtype = n.dtype if n.is_floating_point() else torch.get_default_dtype()
    n = n.to(device=device if device is not None else n.device, dtype=dtype)
    if _checking_values(n):
        bad = ~(_func.plain(n) >= 0)
        if bool(bad.any()):
            raise ValueError(
                f"exponent must be >= 0 and not NaN everywhere, got {_func.plain(n)[bad].flatten()[0].item()}"
            )
    return n


def _exponent_tensor(exponent: Tensor | float, batch_shape: torch.Size, like: Tensor) -> Tensor:
    n = _as_exponent(exponent, like.dtype, like.device)
    try:
        return torch.broadcast_to(n, batch_shape)
    except RuntimeError:
        raise ValueError(
            f"exponent must be broadcastable to the direction shape {tuple(batch_shape)}, got {tuple(n.shape)}"
        ) from None


def _checked_lookup_args(
    faces: Tensor,
    directions: Tensor,
    exponent: Tensor | float,
    margin: float,
    boxes: int | None,
    name: str,
    finite_checked: bool = False,
) -> Tensor:
    """The checks of :func:`glossy_lookup`'s arguments; returns the exponents broadcast to the lookups."""
    _check_faces(faces)
    _check_margin(margin)
    _check_directions(name, directions, min_ndim=2)
    _check_same_device("faces", faces, name, directions)
    _split_batch(faces.shape[0], directions)
    if boxes is not None and boxes not in BOX_MIXTURES:
        raise ValueError(f"boxes must be one of {sorted(BOX_MIXTURES)}, got {boxes!r}")
    if not finite_checked:
        _check_finite_directions(name, directions)
    return _exponent_tensor(exponent, directions.shape[:-1], directions)


def _split_batch(faces_n: int, directions: Tensor) -> None:
    if directions.ndim < 2 or directions.shape[0] != faces_n:
        raise ValueError(
            f"directions must have shape (N, ..., 3) with N = {faces_n} (the batch of the environment), "
            f"got {tuple(directions.shape)}"
        )


def _check_kernel(kernel: str, lobe: str) -> None:
    if kernel not in KERNELS:
        raise ValueError(f"kernel must be one of {list(KERNELS)}, got {kernel!r}")
    if lobe not in LOBES:
        raise ValueError(f"lobe must be one of {list(LOBES)}, got {lobe!r}")


def _kernel_terms(kernel: str, lobe: str, boxes: int | None) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """The fitted half-angle factors and weights of ``boxes`` concentric kernels (checked arguments)."""
    return KERNEL_FITS[(lobe, kernel, DEFAULT_TERMS[(lobe, kernel)] if boxes is None else int(boxes))]


def _roughness_exponent(exponent, roughness, lobe: str, like: Tensor):
    """The exponent the lookup uses: ``exponent`` (Phong) or ``1 / (2 α²) - 1 / 2`` of a roughness α."""
    if lobe == "phong":
        if roughness is not None:
            raise ValueError("roughness is for lobe='ggx' or 'beckmann'; a Phong lobe takes exponent")
        if exponent is None:
            raise ValueError("exponent must be given for lobe='phong'")
        return exponent
    if exponent is not None:
        raise ValueError(f"lobe={lobe!r} takes roughness=, not exponent (got exponent={reprlib.repr(exponent)})")
    if roughness is None:
        raise ValueError(f"roughness must be given for lobe={lobe!r}")
    if isinstance(roughness, (str, bytes)) or (isinstance(roughness, Tensor) and roughness.is_complex()):
        raise TypeError(f"roughness must be a real number or tensor, got {type(roughness).__name__}")
    floating = isinstance(like, Tensor) and like.is_floating_point()
    dtype = like.dtype if floating else torch.get_default_dtype()
    if isinstance(roughness, Tensor):
        a = roughness
    else:
        try:
            a = torch.as_tensor(roughness, dtype=dtype, device=like.device if floating else None)
        except (TypeError, ValueError, RuntimeError):
            raise TypeError(f"roughness must be a real number or tensor, got {reprlib.repr(roughness)}") from None
    if not a.is_floating_point():
        a = a.to(dtype)
    if _checking_values(a):
        plain = _func.plain(a)
        bad = ~(plain > 0) | ~torch.isfinite(plain)
        if bool(bad.any()):
            raise ValueError(f"roughness must be finite and > 0 everywhere, got {plain[bad].flatten()[0].item()}")
    return (0.5 / (a * a) - 0.5).clamp(min=0.0)
