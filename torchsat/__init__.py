"""torchsat: differentiable summed-area tables, spatially varying box filters and glossy reflections.

The compiled operators live in ``torch.ops.torchsat`` (registered by :mod:`torchsat._C`); this
package adds their fake kernels and autograd formulas (:mod:`torchsat.ops`), the documented public
functions (:mod:`torchsat.functional`), module twins (:mod:`torchsat.nn`), the environment-map
code (:mod:`torchsat.envmap`) and image I/O (:mod:`torchsat.io`); the last two load on first
attribute access. Everything composes with ``torch.func`` (:mod:`torchsat._func` says how).
"""

from __future__ import annotations

import torch  # noqa: F401  (loads libtorch, which torchsat._C links against)

try:
    from torchsat import _C  # noqa: F401  (registers torch.ops.torchsat.*)
except ImportError as exc:  # pragma: no cover - only hit on a broken install
    raise ImportError(
        "torchsat's compiled extension torchsat._C could not be loaded "
        f"({exc}). Build it from the project root with:\n"
        "    bash scripts/bootstrap.sh\n"
        "or, inside an environment that already has torch==2.13.0:\n"
        "    pip install --no-build-isolation -e ."
    ) from exc

# ops registers the fake kernels and autograd formulas of torch.ops.torchsat.*.
from torchsat import functional, nn, ops  # noqa: E402,F401
from torchsat.functional import box_filter, box_sample, box_sample_image, sat  # noqa: E402
from torchsat.guided import guided_filter  # noqa: E402

__version__: str = _C.__version__

# Submodules loaded on first attribute access (PEP 562): ``torchsat.envmap`` imports kornia, which
# ``import torchsat`` should not pay for.
_LAZY_SUBMODULES = ("envmap", "io")


def __getattr__(name: str):
    if name in _LAZY_SUBMODULES:
        import importlib

        return importlib.import_module(f"torchsat.{name}")
    raise AttributeError(f"module 'torchsat' has no attribute '{name}'")


def __dir__() -> list[str]:
    return sorted({*globals(), *_LAZY_SUBMODULES})


def build_config() -> dict:
    """Return the build configuration of the compiled extension.

    Returns:
        A dict with ``version``, ``torch_version``, ``openmp`` (whether ``at::parallel_for`` runs
        in parallel), ``simd`` (the SIMD path chosen at run time), ``simd_supported`` (the best
        level it may choose), ``simd_cpu`` (the CPU's best), ``simd_compiled`` (the best level
        compiled in), ``sanitize`` and ``compiler``.

    Example:
        >>> import torchsat
        >>> sorted(torchsat.build_config())[:3]
        ['compiler', 'openmp', 'sanitize']
    """
    return dict(_C.build_config())


__all__ = [
    "__version__",
    "envmap",
    "functional",
    "io",
    "nn",
    "box_filter",
    "box_sample",
    "box_sample_image",
    "build_config",
    "guided_filter",
    "sat",
]
