"""The report of bench_box_filter.py: its cases and methods, tables with ratios to the peers, the chart."""

from __future__ import annotations

from typing import Any

from _common import (
    format_time,
    level_title,
    machine_summary,
    plot_grouped_bars,
    print_table,
    run_caption,
)
from _tables import median_of, ratio, ratios, target

TORCHSAT_METHODS = ["torchsat", "torchsat, image table"]
PEERS = ["cumsum+gather", "cv2", "kornia", "avg_pool2d", "scipy"]
METHODS = TORCHSAT_METHODS + PEERS
CASES = ["r=7", "r=31", "per-pixel r∈[0,31]"]


def _med(rows: list[dict[str, Any]], case: str, method: str, mode: str) -> float | None:
    return median_of(rows, case=case, method=method, mode=mode)


def _rows(data: dict[str, Any], level: str | None) -> list[dict[str, Any]]:
    """The peers' timing rows plus one level's torchsat rows (just the peers for ``None``)."""
    return data["peers"] + (data["levels"][level]["timings"] if level is not None else [])


def _time_rows(rows: list[dict[str, Any]], methods: list[str], *, level_rows: bool) -> list[list[Any]]:
    """Table rows (case, method, times, ratios, repeats) of ``methods``, ratios from ``rows``."""
    table = []
    for case in CASES:
        for method in methods:
            f = _med(rows, case, method, "forward")
            fb = _med(rows, case, method, "forward+backward")
            mine = [r for r in rows if (r["case"], r["method"]) == (case, method)]
            reps = [r["timing"].repeats for r in mine if r["timing"]]
            note = "; ".join(r["note"] for r in mine if r.get("note"))
            if f is None and fb is None and not note:
                continue
            times = {
                "fwd": f,
                "fwd+bwd": fb,
                "cv2 fwd": _med(rows, case, "cv2", "forward"),
                "cumsum+gather fwd": _med(rows, case, "cumsum+gather", "forward"),
                "cumsum+gather fwd+bwd": _med(rows, case, "cumsum+gather", "forward+backward"),
            }
            pairs = [("fwd+bwd", "fwd"), ("fwd", "cv2 fwd")]
            if level_rows:
                pairs += [("cumsum+gather fwd", "fwd"), ("cumsum+gather fwd+bwd", "fwd+bwd")]
            table.append(
                [case, method, format_time(f), format_time(fb), *ratios(times, pairs)]
                + ["/".join(str(n) for n in reps) + (f" {note}" if note else "")]
            )
    return table


def _targets(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The issue's targets from one level's rows (peers included)."""
    targets: list[dict[str, Any]] = []

    def add(name: str, value: float | None, limit: float, upper: bool) -> None:
        targets.append(target(name, value, limit, upper))

    for k in ("r=7", "r=31"):
        add(
            f"{k} fixed: torchsat fwd / cv2 fwd ≤ 1",
            ratio(_med(rows, k, "torchsat", "forward"), _med(rows, k, "cv2", "forward")),
            1.0,
            True,
        )
    pp = "per-pixel r∈[0,31]"
    ts_f, ts_fb = _med(rows, pp, "torchsat", "forward"), _med(rows, pp, "torchsat", "forward+backward")
    for k in ("r=7", "r=31"):
        add(f"per-pixel fwd / cv2 fwd ({k}) ≤ 2", ratio(ts_f, _med(rows, k, "cv2", "forward")), 2.0, True)
    add(
        "cumsum+gather fwd / per-pixel fwd ≥ 25",
        ratio(_med(rows, pp, "cumsum+gather", "forward"), ts_f),
        25.0,
        False,
    )
    add("per-pixel fwd+bwd / fwd ≤ 3", ratio(ts_fb, ts_f), 3.0, True)
    add(
        "(info) cumsum+gather fwd+bwd / torchsat per-pixel fwd+bwd",
        ratio(_med(rows, pp, "cumsum+gather", "forward+backward"), ts_fb),
        float("nan"),
        False,
    )
    return targets


def report(data: dict[str, Any]) -> dict[str, list[dict[str, Any]]]:
    """Print the peers' tables once, then one block per SIMD level; return the targets per level.

    Each level's block has torchsat's checks against the baseline, its times with ratios
    against the peers of the same run, and the issue's targets; with more than one level, a
    table compares torchsat across the levels. The memory table (measured at one level) comes
    last. Every table's caption names the CPU, its SIMD levels, the level used, the threads and
    the torch version.

    Args:
        data: collected results; each level's ``targets`` are stored into
            ``data["levels"][level]``.

    Returns:
        Level -> one dict per target.
    """
    info = data["machine"]
    threads = data["settings"]["threads"]
    print(f"# bench_box_filter — {data['started']}\n")
    print(machine_summary(info))
    if data["torchsat_error"]:
        print(f"torchsat import failed: {data['torchsat_error']}")
    print(f"settings: {data['settings']}\n")
    peer_caption = run_caption(info, None, threads)
    print_table(
        ["check", "max abs diff", "ok"], data["checks"], title="Baseline checks (no torchsat)", caption=peer_caption
    )

    size = data["settings"]["size"]
    what = f"{size}²×3 float32, {threads} thread{'s' if threads != 1 else ''}"
    if data["peers"]:
        print_table(
            ["case", "method", "forward", "fwd+bwd", "fwd+bwd / fwd", "fwd / cv2 fwd", "repeats"],
            _time_rows(data["peers"], PEERS, level_rows=False),
            title=f"Peers, median times, {what} (measured once: they do not use torchsat's SIMD level)",
            caption=peer_caption,
        )

    all_targets: dict[str, list[dict[str, Any]]] = {}
    for lvl, block in data["levels"].items():
        rows = _rows(data, lvl)
        caption = run_caption(info, lvl, threads)
        print(f"## SIMD level {lvl}\n")
        print_table(
            ["check", "max abs diff", "ok"],
            block["checks"],
            title=level_title("torchsat checks against the baseline", lvl),
            caption=caption,
        )
        if block["timings"]:
            print_table(
                [
                    "case",
                    "method",
                    "forward",
                    "fwd+bwd",
                    "fwd+bwd / fwd",
                    "fwd / cv2 fwd",
                    "cumsum+gather fwd / fwd",
                    "cumsum+gather fwd+bwd / fwd+bwd",
                    "repeats",
                ],
                _time_rows(rows, TORCHSAT_METHODS, level_rows=True),
                title=level_title(
                    f"torchsat median times and ratios against the peers, {size}²×3 float32", lvl, threads
                ),
                caption=caption,
            )
        targets = _targets(rows)
        block["targets"] = targets
        all_targets[lvl] = targets
        if not block["timings"]:
            continue  # --memory-only: no times, no targets to show
        print_table(
            ["target", "measured", "met"],
            [
                [t["target"], t["measured"], {True: "yes", False: "NO", None: "—", "info": ""}[t["met"]]]
                for t in targets
            ],
            title=level_title("Targets", lvl, threads),
            caption=caption,
        )

    levels = list(data["levels"])
    if len(levels) > 1 and data["peers"]:
        lowest = levels[0]
        crows = []
        for case in CASES:
            for method in TORCHSAT_METHODS:
                for mode in ("forward", "forward+backward"):
                    med = {lvl: _med(data["levels"][lvl]["timings"], case, method, mode) for lvl in levels}
                    if all(v is None for v in med.values()):
                        continue
                    crows.append(
                        [case, method, mode]
                        + [format_time(med[lvl]) for lvl in levels]
                        + [ratio(med[lowest], med[lvl]) for lvl in levels[1:]]
                    )
        print_table(
            ["case", "method", "mode"] + levels + [f"{lowest} / {lvl}" for lvl in levels[1:]],
            crows,
            title=f"torchsat across SIMD levels, {what} (lowest / level > 1: the level is that many times faster)",
            caption=run_caption(info, ", ".join(levels), threads),
        )

    mem = data.get("memory") or []
    if mem:
        mrows = []
        for m in mem:
            if "error" in m:
                mrows.append(
                    [m["case"], m["method"], f"{m['size']}²×3", None, None, None, None, None, None, m["error"]]
                )
                continue
            mib = m["input_bytes"] / 2**20
            fwd = m["fwd_extra_kib"] / 1024
            kept = m.get("fwd_retained_kib")
            kept = None if kept is None else kept / 1024
            fb = None if m["fwdbwd_extra_kib"] is None else m["fwdbwd_extra_kib"] / 1024
            mrows.append(
                [
                    m["case"],
                    m["method"],
                    f"{m['size']}²×3",
                    round(mib, 2),
                    round(fwd, 1),
                    ratio(fwd, mib),
                    ratio(kept, mib),
                    None if fb is None else round(fb, 1),
                    ratio(fb, mib),
                    m["method_used"],
                ]
            )
        mem_level = data["settings"].get("memory_simd")
        print_table(
            [
                "case",
                "method",
                "image",
                "input MiB",
                "fwd peak extra MiB",
                "fwd / input",
                "held after fwd / input",
                "fwd+bwd peak extra MiB",
                "fwd+bwd / input",
                "how",
            ],
            mrows,
            title=level_title(
                "Peak resident memory above the inputs (fresh subprocess per case; fwd runs with autograd recording)",
                mem_level,
                threads,
            ),
            caption=run_caption(info, mem_level, threads),
        )
    return all_targets


def plot(data: dict[str, Any], path: str) -> None:
    """Save forward and forward+backward bar charts (one group per case).

    torchsat's methods have one bar per SIMD level measured (labelled ``torchsat (avx2)`` and so
    on when more than one level was measured), then the peers one bar each.

    Args:
        data: collected results.
        path: PNG file.
    """
    levels = list(data["levels"])
    sources = []
    for lvl in levels:
        label = "{}" if len(levels) == 1 else f"{{}} ({lvl})"
        sources += [(label.format(m), m, data["levels"][lvl]["timings"]) for m in TORCHSAT_METHODS]
    sources += [(m, m, data["peers"]) for m in PEERS]
    panels = {}
    for mode in ("forward", "forward+backward"):
        series = {}
        for label, method, rows in sources:
            vals = [_med(rows, c, method, mode) for c in CASES]
            if any(v is not None for v in vals):
                series[label] = [None if v is None else v * 1e3 for v in vals]
        panels[mode] = (CASES, series)
    (t0, (c0, s0)), rest = next(iter(panels.items())), dict(list(panels.items())[1:])
    settings = data["settings"]
    plot_grouped_bars(
        path,
        c0,
        s0,
        title=f"{t0}, {settings['size']}²×3 float32, {settings['threads']} threads, SIMD {', '.join(levels) or 'n/a'}",
        ylabel="median time [ms]",
        panels=rest,
    )
