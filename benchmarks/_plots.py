"""Bar and line charts for the benchmark reports (matplotlib, imported on first use)."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_grouped_bars(
    path: str | os.PathLike[str],
    categories: Sequence[str],
    series: dict[str, Sequence[float | None]],
    *,
    title: str = "",
    ylabel: str = "time [ms]",
    log: bool = True,
    panels: dict[str, tuple[Sequence[str], dict[str, Sequence[float | None]]]] | None = None,
) -> Path:
    """Save a grouped bar chart (one group per category, one bar per series) as a PNG.

    Missing values (``None`` or NaN) leave a gap. A series keeps its colour in every panel, and
    the first panel's legend lists all series.

    Args:
        path: output PNG file (parent folders are created).
        categories: group labels along x.
        series: bar label -> one value per category.
        title: figure title.
        ylabel: y-axis label.
        log: logarithmic y axis.
        panels: optional extra subplots, title -> ``(categories, series)``, drawn side by side
            after the main one (the main one is titled ``title`` then).

    Returns:
        The path written.

    Example:
        >>> import tempfile
        >>> p = plot_grouped_bars(Path(tempfile.mkdtemp()) / "b.png", ["a", "b"],
        ...                       {"x": [1.0, 2.0], "y": [3.0, None]})
        >>> p.stat().st_size > 0
        True
    """
    plt = _pyplot()
    all_panels = [(title, categories, series)] + [(t, c, s) for t, (c, s) in (panels or {}).items()]
    labels = list(dict.fromkeys(label for _, _, ser in all_panels for label in ser))
    palette = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    colour = {label: palette[i % len(palette)] for i, label in enumerate(labels)}
    fig, axes = plt.subplots(
        1,
        len(all_panels),
        figsize=(max(6.0, 1.2 * sum(len(c) for _, c, _ in all_panels) + 3), 4.5),
        squeeze=False,
    )
    for ax, (t, cats, ser) in zip(axes[0], all_panels):
        n = max(len(ser), 1)
        width = 0.8 / n
        for k, (label, vals) in enumerate(ser.items()):
            xs = [i + (k - (n - 1) / 2) * width for i in range(len(cats))]
            ys = [float("nan") if v is None else float(v) for v in vals]
            ax.bar(xs, ys, width=width, label=label, color=colour[label])
        ax.set_xticks(range(len(cats)))
        ax.set_xticklabels(cats, rotation=20, ha="right", fontsize=8)
        ax.set_ylabel(ylabel)
        if log:
            ax.set_yscale("log")
        if t:
            ax.set_title(t, fontsize=10)
        ax.grid(axis="y", alpha=0.3, which="both")
    handles = [plt.Rectangle((0, 0), 1, 1, color=colour[label]) for label in labels]
    axes[0][0].legend(handles, labels, fontsize=7)
    fig.tight_layout()
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(p, dpi=120)
    plt.close(fig)
    return p


def plot_lines(
    path: str | os.PathLike[str],
    panels: dict[str, dict[str, tuple[Sequence[float], Sequence[float]]]],
    *,
    xlabel: str = "",
    ylabel: str = "",
    logx: bool = True,
    logy: bool = True,
    ncols: int = 2,
    suptitle: str = "",
    styles: dict[str, dict[str, Any]] | None = None,
    hlines: dict[str, float] | None = None,
) -> Path:
    """Save a grid of line plots as a PNG.

    Args:
        path: output PNG file (parent folders are created).
        panels: panel title -> (line label -> ``(xs, ys)``).
        xlabel: x-axis label of every panel.
        ylabel: y-axis label of every panel.
        logx: logarithmic x axis.
        logy: logarithmic y axis (non-positive values are clipped by matplotlib).
        ncols: panels per row.
        suptitle: figure title.
        styles: line label -> extra ``Axes.plot`` keyword arguments (e.g. ``{"linestyle": "--"}``),
            applied in every panel.
        hlines: label -> y value of a dotted horizontal reference line drawn in every panel
            (e.g. a target).

    Returns:
        The path written.

    Example:
        >>> import tempfile
        >>> p = plot_lines(Path(tempfile.mkdtemp()) / "l.png", {"p": {"a": ([1, 2], [1e-7, 1e-6])}})
        >>> p.stat().st_size > 0
        True
    """
    plt = _pyplot()
    n = max(len(panels), 1)
    ncols = min(ncols, n)
    nrows = (n + ncols - 1) // ncols
    fig, axes = plt.subplots(nrows, ncols, figsize=(5.0 * ncols, 3.6 * nrows), squeeze=False)
    for ax in axes.flat[n:]:
        ax.set_visible(False)
    for ax, (t, lines) in zip(axes.flat, panels.items()):
        for label, (xs, ys) in lines.items():
            kw = {"marker": "o", "markersize": 3, **(styles or {}).get(label, {})}
            ax.plot(list(xs), list(ys), label=label, **kw)
        for label, y in (hlines or {}).items():
            ax.axhline(y, color="black", linestyle=":", linewidth=1, label=label)
        if logx:
            ax.set_xscale("log", base=2)
        if logy:
            ax.set_yscale("log")
        ax.set_title(t, fontsize=9)
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3, which="both")
    axes.flat[0].legend(fontsize=7)
    if suptitle:
        fig.suptitle(suptitle)
    fig.tight_layout()
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(p, dpi=120)
    plt.close(fig)
    return p
