"""Shared helpers for the torchsat benchmarks: machine metadata, threads and the JSON writer.

Timing (:mod:`_timing`, on ``torch.utils.benchmark``), report tables (:mod:`_tables`), SIMD
levels (:mod:`_simd`) and charts (:mod:`_plots`) live in their own modules and are re-exported
here, so every script needs one import: ``from _common import ...`` works when the script is run
as ``python benchmarks/<name>.py``, because Python puts the script's folder first on
``sys.path``. A benchmark reports; it never fails for being slow.

SIMD levels: every benchmark takes ``--simd LEVEL|all`` (:func:`add_simd_argument`,
:func:`resolve_simd`). The peers (OpenCV, kornia, scipy, plain torch) do not depend on
torchsat's level, so a script measures them once and then torchsat once per level, forced with
:func:`simd`; it prints one block per level, whose title names the level and whose caption
(:func:`run_caption`) names the CPU, its SIMD levels, the level used, the thread count and the
torch version. :func:`machine_info` records the same at the top of every JSON file.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import platform
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import torch
from _plots import plot_grouped_bars, plot_lines  # noqa: F401  (re-exported)
from _simd import SIMD_LEVELS, _cpu_model, add_simd_argument, level_title, resolve_simd, simd, simd_config, simd_levels  # noqa: F401
from _tables import format_time, markdown_table, print_table, progress  # noqa: F401  (re-exported)
from _timing import Timing, print_compare, time_fn  # noqa: F401  (re-exported)

__all__ = [
    "SIMD_LEVELS",
    "Timing",
    "time_fn",
    "print_compare",
    "machine_info",
    "machine_summary",
    "run_caption",
    "num_threads",
    "simd_config",
    "simd_levels",
    "add_simd_argument",
    "resolve_simd",
    "simd",
    "level_title",
    "format_time",
    "markdown_table",
    "print_table",
    "write_json",
    "plot_grouped_bars",
    "plot_lines",
    "progress",
]


def _parallel_backend() -> str:
    for line in torch.__config__.parallel_info().splitlines():
        if line.startswith("ATen parallel backend:"):
            return line.split(":", 1)[1].strip()
    return "unknown"



def _threads_value(threads: int | Sequence[int]) -> int | list[int]:
    return threads if isinstance(threads, int) else list(threads)


def machine_info(*, levels: Sequence[str] | None = None, threads: int | Sequence[int] | None = None) -> dict[str, Any]:
    """Describe the machine and software the benchmark runs on.

    Call it before forcing any SIMD level, so that ``simd_default`` is the level torchsat picks.

    Args:
        levels: the SIMD levels the run measures (recorded as ``simd_levels``).
        threads: the thread count(s) the run uses (recorded as ``threads``; default
            ``torch.get_num_threads()``).

    Returns:
        dict with ``cpu`` (model name), ``cores`` (``os.cpu_count()``), ``platform``,
        ``python``, ``torch``, ``torch_threads`` (``torch.get_num_threads()``), ``threads``,
        ``torch_parallel`` (ATen parallel backend, e.g. ``"OpenMP"``), ``loadavg`` (1, 5 and 15
        minute load averages when the report starts: a load above the core count means other
        processes compete and the timings are noisy), ``cv2``, ``kornia`` and ``scipy``
        versions where importable (``None`` otherwise), ``torchsat_version``, ``simd_cpu``,
        ``simd_supported``, ``simd_available`` and ``simd_default`` (see :func:`simd_config`;
        ``None`` without torchsat), ``simd_levels`` (the levels measured) and ``torchsat``
        (``torchsat._C.build_config()`` or ``None`` when the extension is not importable).

    Example:
        >>> info = machine_info(levels=["scalar"], threads=1)
        >>> info["cores"] >= 1 and info["torch"] == torch.__version__, info["simd_levels"], info["threads"]
        (True, ['scalar'], 1)
    """
    info: dict[str, Any] = {
        "cpu": _cpu_model(),
        "cores": os.cpu_count(),
        "platform": platform.platform(),
        "python": sys.version.split()[0],
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "threads": torch.get_num_threads() if threads is None else _threads_value(threads),
        "torch_parallel": _parallel_backend(),
        "loadavg": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
    }
    for mod in ("cv2", "kornia", "scipy"):
        try:
            info[mod] = __import__(mod).__version__
        except Exception:  # noqa: BLE001 - any import failure means "not available"
            info[mod] = None
    cfg = simd_config()
    try:
        import torchsat

        info["torchsat_version"] = torchsat._C.__version__
        info["torchsat"] = dict(torchsat._C.build_config())
    except Exception:  # noqa: BLE001 - the extension may not be built yet
        info["torchsat_version"] = None
        info["torchsat"] = None
    info["simd_cpu"] = cfg and cfg["simd_cpu"]
    info["simd_supported"] = cfg and cfg["simd_supported"]
    info["simd_available"] = cfg and cfg["simd_available"]
    info["simd_default"] = cfg and cfg["simd"]
    info["simd_levels"] = None if levels is None else list(levels)
    return info


def machine_summary(info: dict[str, Any] | None = None) -> str:
    """Format :func:`machine_info` as a short multi-line text for the top of a report.

    Args:
        info: result of :func:`machine_info`; computed when ``None``.

    Returns:
        A few lines of ``key: value`` text.

    Example:
        >>> "torch" in machine_summary()
        True
    """
    info = machine_info() if info is None else info
    ts = info.get("torchsat")
    ts_text = ", ".join(f"{k}={v}" for k, v in ts.items()) if ts else "not importable"
    threads = info.get("threads", info["torch_threads"])
    threads_text = ", ".join(map(str, threads)) if isinstance(threads, list) else str(threads)
    if info.get("simd_supported"):
        measured = ", ".join(info.get("simd_levels") or []) or "—"
        simd_text = (
            f"SIMD: CPU best {info['simd_cpu']}, torchsat may use {', '.join(info['simd_available'])} "
            f"(default {info['simd_default']}); measured: {measured}"
        )
    else:
        simd_text = "SIMD: n/a (torchsat not importable)"
    return "\n".join(
        [
            f"CPU: {info['cpu']} ({info['cores']} logical cores), {info['platform']}",
            simd_text,
            f"Python {info['python']}, torch {info['torch']} ({info['torch_parallel']} backend), "
            f"torchsat {info.get('torchsat_version')}, threads used: {threads_text}",
            f"cv2 {info['cv2']}, kornia {info['kornia']}, scipy {info['scipy']}",
            f"load average (1/5/15 min) at start: {info.get('loadavg')}",
            f"torchsat build: {ts_text}",
        ]
    )


def run_caption(info: dict[str, Any], level: str | None, threads: int | Sequence[int] | None = None) -> str:
    """Return the one-line caption under a report block: CPU, its SIMD levels, level, threads, torch.

    So that a table copied out of the report still says where and how it was measured.

    Args:
        info: result of :func:`machine_info`.
        level: the SIMD level the block measured (``None``: torchsat not importable, or a block
            of peers, which do not depend on it).
        threads: the block's thread count(s); default ``info["threads"]``.

    Returns:
        e.g. ``"CPU: AMD EPYC 7B13 · SIMD: CPU avx2, supported scalar/avx2, used avx2 · threads: 2 ·
        torch 2.13.0 · torchsat 0.1.0"``.

    Example:
        >>> info = machine_info(levels=["scalar"], threads=2)
        >>> "threads: 2" in run_caption(info, "scalar") and "torch " in run_caption(info, None)
        True
    """
    threads = info.get("threads") if threads is None else threads
    threads_text = "/".join(map(str, threads)) if isinstance(threads, (list, tuple)) else str(threads)
    used = level or "n/a (peers do not use torchsat's SIMD level)"
    available = "/".join(info.get("simd_available") or []) or "n/a"
    return (
        f"CPU: {info['cpu']} · SIMD: CPU {info.get('simd_cpu') or 'n/a'}, supported {available}, used {used} · "
        f"threads: {threads_text} · torch {info['torch']} · torchsat {info.get('torchsat_version')}"
    )


@contextlib.contextmanager
def num_threads(n: int) -> Iterator[int]:
    """Run a block with ``n`` intra-op threads in torch (and OpenCV, where installed).

    Restores the previous thread counts on exit.

    Args:
        n: number of threads (>= 1).

    Yields:
        ``n``.

    Raises:
        ValueError: if ``n`` is below 1.

    Example:
        >>> before = torch.get_num_threads()
        >>> with num_threads(1):
        ...     torch.get_num_threads()
        1
        >>> torch.get_num_threads() == before
        True
    """
    if n < 1:
        raise ValueError(f"n: expected a thread count >= 1, got {n}")
    old_torch = torch.get_num_threads()
    cv2 = None
    old_cv2 = None
    try:
        import cv2 as _cv2

        cv2 = _cv2
        old_cv2 = cv2.getNumThreads()
    except ImportError:
        pass
    torch.set_num_threads(n)
    if cv2 is not None:
        cv2.setNumThreads(n)
    try:
        yield n
    finally:
        torch.set_num_threads(old_torch)
        if cv2 is not None and old_cv2 is not None:
            cv2.setNumThreads(old_cv2)

def _jsonable(o: Any) -> Any:
    if isinstance(o, Timing):
        return o.as_dict()
    if dataclasses.is_dataclass(o) and not isinstance(o, type):
        return dataclasses.asdict(o)
    if isinstance(o, torch.dtype):
        return str(o).replace("torch.", "")
    if isinstance(o, torch.Tensor):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def write_json(path: str | os.PathLike[str], data: Any) -> Path:
    """Write ``data`` as indented JSON, creating parent folders.

    :class:`Timing`, dataclasses, ``torch.dtype``, tensors and paths are converted.

    Args:
        path: output file.
        data: JSON-like data.

    Returns:
        The path written.

    Example:
        >>> import tempfile
        >>> p = write_json(Path(tempfile.mkdtemp()) / "r.json", {"t": Timing([1.0], 0)})
        >>> json.loads(p.read_text())["t"]["median_s"]
        1.0
    """
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(data, indent=2, default=_jsonable) + "\n", encoding="utf-8")
    return p
