"""Timing for the benchmarks, on :mod:`torch.utils.benchmark`.

:func:`time_fn` runs ``Timer.blocked_autorange`` (which picks how many calls a timed block needs
for the timer's overhead to vanish, and doubles as a warm-up), then tops the blocks up to
``repeats`` within a time budget, so that slow peers (seconds per call) cost two or three calls
rather than a fixed count. It returns a :class:`Timing` holding the per-call time of every
block; the median is what the reports print. A benchmark reports; it never fails for being slow.

Every labelled measurement is also kept, so that a script can end with :func:`print_compare`:
``torch.utils.benchmark.Compare``'s table of all of them (rows: what was measured, columns: the
SIMD level, thread count or variant).
"""

from __future__ import annotations

import dataclasses
import statistics
import time
from collections.abc import Callable
from typing import Any

import torch
from torch.utils import benchmark

__all__ = ["Timing", "time_fn", "print_compare"]

_MEASUREMENTS: list[benchmark.Measurement] = []


@dataclasses.dataclass
class Timing:
    """Result of :func:`time_fn`: the per-call time of every timed block, in seconds.

    Attributes:
        times: per-call time of each timed block (a block's time over its calls), in order.
        warmup: untimed warm-up calls made before the blocks.
        number: calls per timed block (chosen by ``Timer.blocked_autorange``).
    """

    times: list[float]
    warmup: int
    number: int = 1

    @property
    def median(self) -> float:
        """Median of the blocks' per-call times."""
        return statistics.median(self.times)

    @property
    def min(self) -> float:
        """Fastest block's per-call time."""
        return min(self.times)

    @property
    def iqr(self) -> float:
        """Interquartile range of the blocks' per-call times (0 for fewer than 2 blocks)."""
        if len(self.times) < 2:
            return 0.0
        q = statistics.quantiles(self.times, n=4, method="inclusive")
        return q[2] - q[0]

    @property
    def repeats(self) -> int:
        """Number of timed blocks."""
        return len(self.times)

    def as_dict(self) -> dict[str, Any]:
        """Return a JSON-ready summary.

        Returns:
            dict with ``median_s``, ``min_s``, ``iqr_s``, ``repeats``, ``number``, ``warmup``
            and ``times_s``.

        Example:
            >>> Timing([1.0, 2.0, 3.0], warmup=1).as_dict()["median_s"]
            2.0
        """
        return {
            "median_s": self.median,
            "min_s": self.min,
            "iqr_s": self.iqr,
            "repeats": self.repeats,
            "number": self.number,
            "warmup": self.warmup,
            "times_s": list(self.times),
        }


def time_fn(
    fn: Callable[[], Any],
    *,
    warmup: int = 1,
    repeats: int = 5,
    min_run_time: float = 0.2,
    max_total_s: float | None = None,
    setup: Callable[[], Any] | None = None,
    label: str | None = None,
    sub_label: str | None = None,
    description: str | None = None,
) -> Timing:
    """Time ``fn()`` with ``torch.utils.benchmark.Timer.blocked_autorange``.

    ``warmup`` untimed calls, then ``blocked_autorange(min_run_time)``, then more blocks of the
    same size until there are ``repeats`` of them or the timed blocks add up to ``max_total_s``.
    The timer runs with torch's current thread count (``Timer``'s default would be one thread).

    Args:
        fn: zero-argument callable to time (its result is discarded).
        warmup: untimed calls before timing; they stop early once one call exceeds
            ``max_total_s``.
        repeats: timed blocks wanted.
        min_run_time: seconds ``blocked_autorange`` measures for (capped by ``max_total_s``).
        max_total_s: stop adding blocks once the timed ones add up to this many seconds.
        setup: callable run before every call of ``fn``, inside the timed statement (keep it
            cheap: zeroing ``.grad`` fields, say).
        label: ``Compare``'s table name; with a label the measurement is kept for
            :func:`print_compare`.
        sub_label: ``Compare``'s row name (what was measured).
        description: ``Compare``'s column name (the level, thread count or variant).

    Returns:
        A :class:`Timing` with the per-call time of each block.

    Raises:
        ValueError: if ``repeats`` is below 1, or ``warmup`` or ``min_run_time`` is negative.

    Example:
        >>> t = time_fn(lambda: sum(range(100)), warmup=1, repeats=3, min_run_time=0.01)
        >>> t.repeats >= 3, t.number >= 1, 0 < t.median < 1e-3
        (True, True, True)
    """
    if repeats < 1:
        raise ValueError(f"repeats: expected >= 1, got {repeats}")
    if warmup < 0 or min_run_time < 0:
        raise ValueError(f"warmup and min_run_time: expected >= 0, got {warmup} and {min_run_time}")
    done = 0
    for _ in range(warmup):
        t0 = time.perf_counter()
        if setup is not None:
            setup()
        fn()
        done += 1
        if max_total_s is not None and time.perf_counter() - t0 > max_total_s:
            break
    timer = benchmark.Timer(
        stmt="fn()" if setup is None else "setup(); fn()",
        globals={"fn": fn, "setup": setup},
        num_threads=torch.get_num_threads(),
        label=label or "",
        sub_label=sub_label,
        description=description or "",
    )
    run_time = min_run_time if max_total_s is None else min(min_run_time, max_total_s)
    m = timer.blocked_autorange(min_run_time=run_time)
    raw = list(m.raw_times)
    while len(raw) < repeats and (max_total_s is None or sum(raw) < max_total_s):
        raw += timer.timeit(m.number_per_run).raw_times
    m = benchmark.Measurement(number_per_run=m.number_per_run, raw_times=raw, task_spec=m.task_spec)
    if label:
        _MEASUREMENTS.append(m)
    return Timing([t / m.number_per_run for t in raw], warmup=done, number=m.number_per_run)


def print_compare(title: str | None = None) -> None:
    """Print ``torch.utils.benchmark.Compare`` over every labelled :func:`time_fn` so far.

    One table per ``label``, a row per ``sub_label``, a column per ``description``. Prints
    nothing when no measurement was labelled.

    Args:
        title: optional heading printed before the tables.

    Example:
        >>> _ = time_fn(lambda: None, repeats=1, min_run_time=0.001, label="demo", sub_label="noop")
        >>> print_compare()  # doctest: +ELLIPSIS
        [... demo ...]
        ...
    """
    if not _MEASUREMENTS:
        return
    if title:
        print(f"### {title}\n")
    benchmark.Compare(_MEASUREMENTS).print()
