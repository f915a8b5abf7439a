"""Report formatting for the benchmarks: times with units, ratios and targets, markdown tables, progress bars."""

from __future__ import annotations

import sys
from collections.abc import Iterable, Mapping, Sequence
from typing import Any, TypeVar

T = TypeVar("T")

__all__ = ["format_time", "markdown_table", "median_of", "print_table", "progress", "ratio", "ratios", "target"]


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


def median_of(rows: Iterable[Mapping[str, Any]], stat: str = "median", **fields: Any) -> float | None:
    """The ``stat`` of the ``timing`` of the first timed row whose ``fields`` match (None if there is none).

    Args:
        rows: timing rows, dicts with a ``timing`` (:class:`_timing.Timing` or None) and key fields.
        stat: the :class:`_timing.Timing` attribute to read (``"median"``, ``"min"``).
        **fields: the key fields a row must have (``case=``, ``method=``, ...).

    Returns:
        The statistic in seconds, or None when no matching row was timed.

    Example:
        >>> class T:
        ...     median, min = 2e-3, 1e-3
        >>> rows = [{"case": "a", "method": "cv2", "timing": None}, {"case": "a", "method": "ts", "timing": T()}]
        >>> median_of(rows, case="a", method="ts"), median_of(rows, "min", case="a", method="ts")
        (0.002, 0.001)
        >>> median_of(rows, case="a", method="cv2") is None
        True
    """
    for r in rows:
        if r["timing"] is not None and all(r[k] == v for k, v in fields.items()):
            return getattr(r["timing"], stat)
    return None


def ratio(a: float | None, b: float | None) -> float | None:
    """``a / b``, or None where either is missing or ``b`` is 0.

    Example:
        >>> ratio(3.0, 2.0), ratio(None, 2.0), ratio(1.0, 0.0)
        (1.5, None, None)
    """
    return None if a is None or b is None or b == 0 else a / b


def ratios(times: Mapping[Any, float | None], pairs: Iterable[tuple[Any, Any]]) -> list[float | None]:
    """The cells of a ratio row: :func:`ratio` of ``times[a]`` and ``times[b]`` for each ``(a, b)``.

    Args:
        times: time (or None) per method.
        pairs: ``(numerator, denominator)`` methods, one per cell; a method ``times`` lacks is missing.

    Returns:
        One ratio (or None) per pair.

    Example:
        >>> ratios({"auto": 2.0, "copy": 1.0, "cv2": None}, [("auto", "copy"), ("cv2", "auto"), ("copy", "x")])
        [2.0, None, None]
    """
    return [ratio(times.get(a), times.get(b)) for a, b in pairs]


def target(name: str, value: float | None, limit: float, upper: bool) -> dict[str, Any]:
    """One target of a report: ``value`` against ``limit``, an upper bound (``upper``) or a lower one.

    Args:
        name: what is compared, with the bound (``"auto/cv2 ≤ 1"``).
        value: the measured ratio, or None when it was not measured.
        limit: the bound; NaN for an informative row that is no target.
        upper: whether ``value`` must be at most ``limit`` (else at least).

    Returns:
        ``{"target", "measured", "limit", "met"}``, ``met`` True, False, None (not measured) or ``"info"``.

    Example:
        >>> target("a/b ≤ 1", 0.8, 1.0, True)["met"], target("a/b ≥ 5", 4.0, 5.0, False)["met"]
        (True, False)
    """
    if limit != limit:  # NaN limit: an informative row, not a target
        met: bool | str | None = "info"
    else:
        met = None if value is None else (value <= limit if upper else value >= limit)
    return {"target": name, "measured": value, "limit": limit, "met": met}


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
