"""Shared helpers for the torchsat benchmarks: timing, machine info, threads, tables, JSON.

The SIMD helpers live in ``_simd.py`` and the charts in ``_plots.py``; both are re-exported here.

Every benchmark script in this folder imports this module (``from _common import ...`` works
when the script is run as ``python benchmarks/<name>.py``, because Python puts the script's
folder first on ``sys.path``). A benchmark reports; it never fails for being slow.

Timing follows one rule everywhere: ``warmup`` untimed calls, then ``repeats`` timed calls with
:func:`time.perf_counter`, reporting the median (plus min and interquartile range). A total time
budget caps the repeats of very slow peers (for example ``F.avg_pool2d`` at large radii).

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
import statistics
import sys
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any, TypeVar

import torch
from _plots import plot_grouped_bars, plot_lines  # noqa: F401  (re-exported)
from _simd import SIMD_LEVELS, _cpu_model, add_simd_argument, level_title, resolve_simd, simd, simd_config, simd_levels  # noqa: F401

T = TypeVar("T")

__all__ = [
    "SIMD_LEVELS",
    "Timing",
    "time_fn",
    "calibrate_number",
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


@dataclasses.dataclass
class Timing:
    """Result of :func:`time_fn`: all timed runs and their summary statistics, in seconds.

    Attributes:
        times: the individual timed runs, in call order.
        warmup: number of untimed warm-up calls made before them.
    """

    times: list[float]
    warmup: int

    @property
    def median(self) -> float:
        """Median of the timed runs."""
        return statistics.median(self.times)

    @property
    def min(self) -> float:
        """Fastest timed run."""
        return min(self.times)

    @property
    def iqr(self) -> float:
        """Interquartile range of the timed runs (0 for fewer than 2 runs)."""
        if len(self.times) < 2:
            return 0.0
        q = statistics.quantiles(self.times, n=4, method="inclusive")
        return q[2] - q[0]

    @property
    def repeats(self) -> int:
        """Number of timed runs."""
        return len(self.times)

    def as_dict(self) -> dict[str, Any]:
        """Return a JSON-ready summary.

        Returns:
            dict with ``median_s``, ``min_s``, ``iqr_s``, ``repeats``, ``warmup`` and ``times_s``.

        Example:
            >>> Timing([1.0, 2.0, 3.0], warmup=1).as_dict()["median_s"]
            2.0
        """
        return {
            "median_s": self.median,
            "min_s": self.min,
            "iqr_s": self.iqr,
            "repeats": self.repeats,
            "warmup": self.warmup,
            "times_s": list(self.times),
        }


def time_fn(
    fn: Callable[[], Any],
    *,
    warmup: int = 1,
    repeats: int = 5,
    min_repeats: int = 1,
    max_total_s: float | None = None,
    setup: Callable[[], Any] | None = None,
    number: int = 1,
) -> Timing:
    """Time ``fn()``: ``warmup`` untimed calls, then up to ``repeats`` timed ones.

    Args:
        fn: zero-argument callable to time (its result is discarded).
        warmup: untimed calls before timing (first-call allocation, caches, lazy init).
        repeats: maximum number of timed calls.
        min_repeats: timed calls made even when ``max_total_s`` is already exceeded.
        max_total_s: stop timing once the timed calls add up to this many seconds (after
            ``min_repeats``). ``None`` means always do ``repeats`` calls. The warm-up is skipped
            when a single call already exceeds this budget.
        setup: optional untimed callable run before every call (warm-up included), e.g. to
            zero gradients.
        number: calls of ``fn`` per timed sample; each sample records their mean time. Use it
            for calls of a few microseconds, where one call is below the timer's noise.

    Returns:
        A :class:`Timing` with the individual times.

    Raises:
        ValueError: if ``repeats`` or ``min_repeats`` is below 1, or ``warmup`` is negative.

    Example:
        >>> t = time_fn(lambda: sum(range(100)), warmup=1, repeats=3)
        >>> t.repeats, t.median >= 0
        (3, True)
    """
    if repeats < 1 or min_repeats < 1:
        raise ValueError(f"repeats and min_repeats: expected >= 1, got {repeats} and {min_repeats}")
    if warmup < 0:
        raise ValueError(f"warmup: expected >= 0, got {warmup}")
    if number < 1:
        raise ValueError(f"number: expected >= 1, got {number}")

    def one() -> float:
        if setup is not None:
            setup()
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        return (time.perf_counter() - t0) / number

    times: list[float] = []
    done_warmup = 0
    for _ in range(warmup):
        dt = one()
        done_warmup += 1
        if max_total_s is not None and dt > max_total_s:
            # One call is already over budget: keep this run as a timed one (it ran warm enough
            # to be informative for slow peers) rather than spending more time.
            times.append(dt)
            break
    while len(times) < repeats:
        if max_total_s is not None and len(times) >= min_repeats and number * sum(times) >= max_total_s:
            break
        times.append(one())
    return Timing(times=times, warmup=done_warmup)


def calibrate_number(fn: Callable[[], Any], *, target_s: float = 2e-3, max_number: int = 1000) -> int:
    """Pick how many calls of ``fn`` one timed sample needs to last about ``target_s``.

    Calls ``fn`` once (untimed for the result, but it also serves as a warm-up).

    Args:
        fn: zero-argument callable.
        target_s: wanted duration of one sample.
        max_number: upper bound on the result.

    Returns:
        A call count in ``[1, max_number]`` for :func:`time_fn`'s ``number``.

    Example:
        >>> calibrate_number(lambda: None, max_number=50)
        50
    """
    t0 = time.perf_counter()
    fn()
    dt = time.perf_counter() - t0
    if dt <= 0:
        return max_number
    return int(min(max_number, max(1, round(target_s / dt))))


def _parallel_backend() -> str:
    for line in torch.__config__.parallel_info().splitlines():
        if line.startswith("ATen parallel backend:"):
            return line.split(":", 1)[1].strip()
    return "unknown"


"""torchsat's SIMD levels, lowest first (the names ``torchsat._C.set_simd`` takes)."""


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


def format_time(seconds: float | None) -> str:
    """Format a duration with a unit that keeps 3 significant digits.

    Args:
        seconds: duration in seconds, or ``None`` / NaN for "not measured".

    Returns:
        e.g. ``"4.93 ms"``, ``"812 µs"``, ``"1.71 s"``, or ``"—"``.

    Example:
        >>> format_time(0.004931), format_time(1.7123), format_time(None)
        ('4.93 ms', '1.71 s', '—')
    """
    if seconds is None or seconds != seconds:
        return "—"
    v, unit = seconds / 1e-9, "ns"
    for scale, name in ((1.0, "s"), (1e-3, "ms"), (1e-6, "µs")):
        if seconds >= scale:
            v, unit = seconds / scale, name
            break
    return f"{v:.3g} {unit}" if v < 100 else f"{v:.0f} {unit}"


def markdown_table(headers: Sequence[str], rows: Iterable[Sequence[Any]]) -> str:
    """Render rows as a GitHub-flavoured markdown table.

    Columns whose cells are all numbers (or ``None``) are right-aligned, others left-aligned.
    Floats are written with ``:.3g``; ``None`` and NaN as ``—``.

    Args:
        headers: column titles.
        rows: one sequence per row, of the same length as ``headers``.

    Returns:
        The table as text, without a trailing newline.

    Raises:
        ValueError: if a row's length differs from ``len(headers)``.

    Example:
        >>> print(markdown_table(["case", "ms"], [["copy", 4.9], ["cumsum", 172.0]]))
        | case   |  ms |
        |:-------|----:|
        | copy   | 4.9 |
        | cumsum | 172 |
    """

    def cell(v: Any) -> str:
        if v is None:
            return "—"
        if isinstance(v, float):
            return "—" if v != v else f"{v:.3g}"
        return str(v)

    raw_rows = [list(r) for r in rows]
    for r in raw_rows:
        if len(r) != len(headers):
            raise ValueError(f"rows: expected {len(headers)} cells per row, got {len(r)}: {r!r}")
    text_rows = [[cell(v) for v in r] for r in raw_rows]
    cols = list(zip(*text_rows)) if text_rows else [() for _ in headers]
    numeric = [
        bool(raw_rows) and all(isinstance(r[k], (int, float)) or r[k] is None for r in raw_rows)
        for k in range(len(headers))
    ]
    widths = [max([len(h)] + [len(s) for s in c]) for h, c in zip(headers, cols)]
    widths = [max(w, 3) for w in widths]

    def fmt(cells: Sequence[str]) -> str:
        parts = [s.rjust(w) if num else s.ljust(w) for s, w, num in zip(cells, widths, numeric)]
        return "| " + " | ".join(parts) + " |"

    sep = (
        "|"
        + "|".join((("-" * (w + 1) + ":") if num else (":" + "-" * (w + 1))) for w, num in zip(widths, numeric))
        + "|"
    )
    return "\n".join([fmt(list(headers)), sep] + [fmt(r) for r in text_rows])


def print_table(
    headers: Sequence[str], rows: Iterable[Sequence[Any]], *, title: str | None = None, caption: str | None = None
) -> None:
    """Print :func:`markdown_table` output, optionally under a ``### title`` line and a caption.

    Args:
        headers: column titles.
        rows: table rows.
        title: optional heading printed before the table.
        caption: optional line printed between the title and the table (e.g. :func:`run_caption`).

    Example:
        >>> print_table(["a"], [[1]], title="t")
        ### t
        <BLANKLINE>
        |   a |
        |----:|
        |   1 |
        <BLANKLINE>
    """
    if title:
        print(f"### {title}\n")
    if caption:
        print(f"{caption}\n")
    print(markdown_table(headers, rows))
    print()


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


def progress(
    iterable: Iterable[T], *, desc: str = "", total: int | None = None, disable: bool | None = None
) -> Iterable[T]:
    """Wrap a long loop in a tqdm progress bar on stderr (a no-op without tqdm or a terminal).

    Args:
        iterable: the loop's iterable.
        desc: label shown before the bar.
        total: number of items, when ``len(iterable)`` does not work.
        disable: force the bar off (``True``) or on (``False``); ``None`` shows it only when
            stderr is a terminal, so piped reports stay clean.

    Returns:
        An iterable yielding the same items.

    Example:
        >>> list(progress(range(3), desc="demo", disable=True))
        [0, 1, 2]
    """
    if disable is None:
        disable = not sys.stderr.isatty()
    if disable:
        return iterable
    try:
        from tqdm import tqdm
    except ImportError:
        return iterable
    return tqdm(iterable, desc=desc, total=total, leave=False, file=sys.stderr)
