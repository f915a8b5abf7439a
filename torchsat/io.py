r"""Image reading and writing through OpenImageIO (EXR, HDR, PNG, ...), with a documented tone map.

Images are ``(C, H, W)`` float tensors holding *linear* values. High-dynamic-range formats
(``.exr``, ``.hdr``) are written as linear floats (EXR as half floats unless ``dtype`` asks for
float32). Low-dynamic-range formats (``.png``, ``.jpg``, ``.tif`` ...) are written as 8-bit sRGB
through :func:`tonemap`: exposure ``2^exposure``, then the operator (``"reinhard"``: ``x / (1 + x)``
per channel; ``"aces"``: Narkowicz's fit of the ACES filmic curve,
``x (2.51 x + 0.03) / (x (2.43 x + 0.59) + 0.14)``; ``"clamp"``: none), clamped to ``[0, 1]``, then the
sRGB transfer function (``12.92 x`` below 0.0031308, ``1.055 x^(1/2.4) - 0.055`` above).
When reading an 8-bit image the sRGB transfer function is inverted, so reading returns linear
values in every case.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from torchsat import _checks

try:
    import OpenImageIO as oiio
except ImportError as e:  # an optional dependency: the `io` extra
    raise ImportError(
        "torchsat.io needs OpenImageIO, which is not installed: pip install 'torchsat[io]'"
    ) from e

__all__ = ["HDR_EXTENSIONS", "read_image", "write_image", "tonemap", "srgb_encode", "srgb_decode"]

HDR_EXTENSIONS: tuple[str, ...] = (".exr", ".hdr")
"""File extensions written as linear floating point (everything else is tone mapped to 8 bits)."""

_TONEMAPS = ("reinhard", "aces", "clamp")


def srgb_encode(linear: Tensor) -> Tensor:
    r"""Apply the sRGB transfer function (linear ``[0, 1]`` to display-encoded ``[0, 1]``).

    Args:
        linear: linear values (clamped to ``[0, 1]`` first).

    Returns:
        Encoded values, same shape and dtype.

    Example:
        >>> srgb_encode(torch.tensor([0.0, 0.0031308, 0.5, 1.0]))
        tensor([0.0000, 0.0404, 0.7354, 1.0000])

    Note:
        Elementwise.
    """
    x = linear.clamp(0.0, 1.0)
    return torch.where(x <= 0.0031308, 12.92 * x, 1.055 * x.clamp(min=0.0031308) ** (1 / 2.4) - 0.055)


def srgb_decode(encoded: Tensor) -> Tensor:
    r"""Invert :func:`srgb_encode` (display-encoded ``[0, 1]`` to linear).

    Args:
        encoded: sRGB-encoded values in ``[0, 1]``.

    Returns:
        Linear values, same shape and dtype.

    Example:
        >>> srgb_decode(srgb_encode(torch.tensor([0.25, 0.75])))
        tensor([0.2500, 0.7500])

    Note:
        Elementwise.
    """
    x = encoded.clamp(0.0, 1.0)
    return torch.where(x <= 0.04045, x / 12.92, ((x.clamp(min=0.04045) + 0.055) / 1.055) ** 2.4)


def tonemap(image: Tensor, *, exposure: float = 0.0, operator: str = "reinhard") -> Tensor:
    r"""Tone map linear HDR values to display-encoded ``[0, 1]`` (exposure, operator, sRGB).

    ``y = srgb_encode(op(2^exposure · x))`` with ``op`` one of ``"reinhard"`` (``x / (1 + x)``),
    ``"aces"`` (Narkowicz's ACES fit) or ``"clamp"`` (identity; values clamped to ``[0, 1]``).
    Negative inputs are treated as 0.

    Args:
        image: linear values, any shape.
        exposure: exposure in stops.
        operator: ``"reinhard"``, ``"aces"`` or ``"clamp"``.

    Returns:
        Values in ``[0, 1]``, same shape and dtype.

    Example:
        >>> tonemap(torch.tensor([0.0, 1.0, 1000.0]))
        tensor([0.0000, 0.7354, 0.9996])

    Note:
        Elementwise.
    """
    _checks.choice(operator, _TONEMAPS, "operator", "tonemap")
    x = image.clamp(min=0.0) * (2.0 ** float(exposure))
    if operator == "reinhard":
        x = x / (1 + x)
    elif operator == "aces":
        x = x * (2.51 * x + 0.03) / (x * (2.43 * x + 0.59) + 0.14)
    return srgb_encode(x)


def read_image(path: str | os.PathLike, *, dtype: torch.dtype = torch.float32) -> Tensor:
    r"""Read an image file with OpenImageIO as a linear ``(C, H, W)`` tensor.

    Floating-point files (EXR, HDR) are returned as stored; integer files (PNG, JPEG, ...) are
    scaled to ``[0, 1]`` and sRGB-decoded to linear values.

    Args:
        path: file to read (any format OpenImageIO reads).
        dtype: floating dtype of the result.

    Returns:
        The image, channels first.

    Shape:
        - output: :math:`(C, H, W)`

    Example:
        >>> from importlib.resources import files
        >>> env = read_image(files("torchsat") / "data" / "studio.exr")
        >>> env.shape, env.dtype
        (torch.Size([3, 512, 1024]), torch.float32)

    Note:
        One OpenImageIO read and a copy into a tensor; needs OpenImageIO (pip install
        'torchsat[io]').
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"path: no such image file: {str(path)!r}")
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise OSError(f"path: OpenImageIO cannot open {str(path)!r}: {oiio.geterror()}")
    try:
        spec = inp.spec()
        is_float = spec.format.basetype in (oiio.HALF, oiio.FLOAT, oiio.DOUBLE)
        pixels = inp.read_image(0, 0, 0, spec.nchannels, oiio.FLOAT)
        if pixels is None:
            raise OSError(f"path: OpenImageIO failed to read {str(path)!r}: {inp.geterror()}")
    finally:
        inp.close()
    arr = np.asarray(pixels, dtype=np.float32).reshape(spec.height, spec.width, spec.nchannels)
    image = torch.from_numpy(arr.copy()).permute(2, 0, 1).contiguous()
    if not is_float:
        image = srgb_decode(image)
    return image.to(dtype)


def write_image(
    path: str | os.PathLike,
    image: Tensor,
    *,
    exposure: float = 0.0,
    operator: str = "reinhard",
    dtype: torch.dtype = torch.float16,
) -> Path:
    r"""Write a linear ``(C, H, W)`` image with OpenImageIO; tone mapped for 8-bit formats.

    ``.exr`` and ``.hdr`` files get the linear values (EXR in ``dtype``: float16 or float32, zip
    compressed); any other extension gets ``tonemap(image, exposure=..., operator=...)`` quantised
    to 8 bits. Parent folders are created.

    Args:
        path: output file; the extension picks the format.
        image: linear image (1, 3 or 4 channels), detached and moved to the CPU.
        exposure: exposure in stops for 8-bit formats.
        operator: tone-map operator for 8-bit formats (see :func:`tonemap`).
        dtype: EXR pixel type, ``torch.float16`` or ``torch.float32``.

    Returns:
        The path written.

    Shape:
        - image: :math:`(C, H, W)`

    Example:
        >>> import tempfile
        >>> img = torch.rand(3, 4, 6)
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     back = read_image(write_image(Path(tmp) / "x.exr", img, dtype=torch.float32))
        >>> torch.equal(back, img)
        True

    Note:
        One OpenImageIO write of a CPU copy; needs OpenImageIO (pip install 'torchsat[io]').
    """
    fn = "write_image"
    if not isinstance(image, Tensor):
        _checks.fail_type(fn, f"expected image to be a tensor, but got {type(image).__name__}")
    if image.ndim != 3 or image.shape[0] not in (1, 3, 4):
        _checks.fail(fn, f"expected image of shape (C, H, W) with C = 1, 3 or 4, but got {list(image.shape)}")
    if not image.is_floating_point():
        _checks.fail(fn, f"expected image to be floating, but got {image.dtype}")
    _checks.choice(dtype, (torch.float16, torch.float32), "dtype", fn)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    c, h, w = image.shape
    image = image.detach().cpu()
    hdr = path.suffix.lower() in HDR_EXTENSIONS
    if hdr:
        fmt = oiio.HALF if (dtype == torch.float16 and path.suffix.lower() == ".exr") else oiio.FLOAT
        arr = image.to(torch.float32).permute(1, 2, 0).contiguous().numpy()
    else:
        fmt = oiio.UINT8
        mapped = tonemap(image.to(torch.float32), exposure=exposure, operator=operator)
        arr = (mapped * 255 + 0.5).floor().clamp(0, 255).to(torch.uint8).permute(1, 2, 0).contiguous().numpy()
    out = oiio.ImageOutput.create(str(path))
    if out is None:
        raise OSError(f"path: OpenImageIO cannot write {str(path)!r}: {oiio.geterror()}")
    spec = oiio.ImageSpec(w, h, c, fmt)
    if path.suffix.lower() == ".exr":
        spec.attribute("compression", "zip")
    try:
        if not out.open(str(path), spec):
            raise OSError(f"path: OpenImageIO cannot open {str(path)!r} for writing: {out.geterror()}")
        if not out.write_image(arr):
            raise OSError(f"path: OpenImageIO failed to write {str(path)!r}: {out.geterror()}")
    finally:
        out.close()
    return path
