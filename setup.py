"""Build script for torchsat's C++ extension (``torchsat._C``).

Environment variables:
    TORCHSAT_DEBUG=1      build with -O0 -g.
    TORCHSAT_PROFILE=1    keep the debug info (-g) of an -O3 build, for perf annotate with source
                          lines (by default -g0: a fifth less compile time, a smaller module).
    TORCHSAT_SANITIZE=1   build with AddressSanitizer and UndefinedBehaviorSanitizer at -O0 -g1
                          (line tables: reports name file and line, and compile faster than -g),
                          with only the SIMD levels this machine can run (a sanitizer run cannot
                          test the others); see scripts/sanitize.sh.
    TORCHSAT_SIMD_LEVELS=scalar|avx2|avx512f   compile the SIMD levels up to this one only
                          (default: all of them, or for TORCHSAT_SANITIZE=1 this machine's best).
"""

import glob
import os
import sys
import sysconfig

import torch
from setuptools import find_packages, setup
from torch.utils.cpp_extension import BuildExtension, CppExtension

ROOT = os.path.dirname(os.path.abspath(__file__))
VERSION = "0.1.0"


def _openmp_backend() -> bool:
    # at::parallel_for runs serially unless the extension is compiled with the same
    # parallel backend as torch; the CPU wheels use OpenMP.
    return "OpenMP" in torch.__config__.parallel_info()


_LEVELS = ("scalar", "avx2", "avx512f")


def _machine_simd() -> str:
    """The best SIMD level of the CPU building (what a test run on this machine can force)."""
    try:
        with open("/proc/cpuinfo") as f:
            flags = next((line.split() for line in f if line.startswith("flags")), [])
    except OSError:
        return "avx512f"
    if "avx512f" in flags:
        return "avx512f"
    return "avx2" if "avx2" in flags and "fma" in flags else "scalar"


def _simd_levels(sanitize: bool) -> int:
    """How many SIMD levels to compile (1: scalar only ... 3: up to avx512f)."""
    name = os.environ.get("TORCHSAT_SIMD_LEVELS") or (_machine_simd() if sanitize else "avx512f")
    if name not in _LEVELS:
        sys.exit(f"setup.py: TORCHSAT_SIMD_LEVELS must be one of {', '.join(_LEVELS)}, but got '{name}'")
    return _LEVELS.index(name) + 1


def _extension() -> CppExtension:
    sources = sorted(glob.glob(os.path.join("csrc", "**", "*.cpp"), recursive=True))
    # The CPU kernels (the longest compiles) first: ninja starts jobs in this order, so the short
    # files fill the last slots instead of one long file finishing alone.
    sources.sort(key=lambda path: not path.startswith(os.path.join("csrc", "ops", "cpu", "")))
    debug = os.environ.get("TORCHSAT_DEBUG", "0") == "1"
    sanitize = os.environ.get("TORCHSAT_SANITIZE", "0") == "1"
    profile = os.environ.get("TORCHSAT_PROFILE", "0") == "1"
    if sanitize:
        cxx = ["-O0", "-g1"]
    elif debug:
        cxx = ["-O0", "-g"]
    else:
        cxx = ["-O3"] + ([] if profile else ["-g0"])
    cxx += ["-std=c++17", "-fvisibility=hidden", "-Wall", "-Wno-unknown-pragmas"]
    # no errno from sqrt and no FP traps: lets loops with sqrt and selects vectorise (values are unchanged)
    cxx += ["-fno-math-errno", "-fno-trapping-math"]
    link = []
    openmp = _openmp_backend()
    if openmp:
        cxx.append("-fopenmp")
        link.append("-fopenmp")
    if sanitize:
        flags = ["-fsanitize=address,undefined", "-fno-omit-frame-pointer", "-fno-sanitize-recover=undefined"]
        cxx += flags
        link += flags
    macros = [
        ("TORCHSAT_VERSION", f'"{VERSION}"'),
        ("TORCHSAT_OPENMP", "1" if openmp else "0"),
        ("TORCHSAT_SANITIZE", "1" if sanitize else "0"),
        ("TORCHSAT_SIMD_LEVELS", str(_simd_levels(sanitize))),
    ]
    return CppExtension(
        name="torchsat._C",
        sources=sources,
        include_dirs=[os.path.join(ROOT, "csrc")],
        define_macros=macros,
        extra_compile_args={"cxx": cxx},
        extra_link_args=link,
    )


class _BuildExtension(BuildExtension):
    """Compile into one persistent ``build/temp.<platform>-<python>`` directory.

    ``pip install -e .`` (and ``python -m build``) hand build_ext a fresh temporary directory, so
    ninja recompiled every file on every install; here every build of this tree (editable install,
    ``build_ext --inplace``, wheel) shares one object directory, and ninja recompiles only what
    changed (a changed compile command, such as TORCHSAT_DEBUG=1, recompiles everything).
    """

    def finalize_options(self):
        super().finalize_options()
        tag = f"{sysconfig.get_platform()}-{sys.implementation.cache_tag}"
        self.build_temp = os.path.join(ROOT, "build", f"temp.{tag}")


setup(
    name="torchsat",
    version=VERSION,
    description="Differentiable summed-area tables, spatially varying box filters and glossy "
    "environment reflections for PyTorch",
    packages=find_packages(include=["torchsat", "torchsat.*"]),
    package_data={"torchsat": ["py.typed", "data/*.exr", "data/*.md"]},
    ext_modules=[_extension()],
    cmdclass={"build_ext": _BuildExtension.with_options(use_ninja=True)},
    python_requires=">=3.10",
    # The extension is compiled against one torch (pyproject.toml's build requirement) and the
    # tests run with the pins of requirements.txt; the ranges say what those cover.
    install_requires=["torch>=2.13,<2.14", "numpy>=1.26", "kornia>=0.9,<0.10"],
    extras_require={"io": ["OpenImageIO>=3.2,<3.3"]},
)
