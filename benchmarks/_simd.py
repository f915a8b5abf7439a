"""The benchmarks' SIMD levels: the --simd option, forcing a level, titles that name it."""

from __future__ import annotations

import argparse
import contextlib
import os
import platform
from collections.abc import Iterator
from typing import Any

SIMD_LEVELS: tuple[str, ...] = ("scalar", "avx2", "avx512f")



def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def simd_config() -> dict[str, Any] | None:
    """Return torchsat's SIMD state, or ``None`` when the extension is not importable.

    Returns:
        dict with ``simd`` (the level in use now), ``simd_supported`` (the best level torchsat
        may use: the CPU's best, or lower where the environment variable ``TORCHSAT_SIMD`` caps
        it), ``simd_cpu`` (the CPU's own best level; ``simd_supported`` on builds that do not
        report it) and ``simd_available`` (every level torchsat may use, lowest first).

    Example:
        >>> cfg = simd_config()
        >>> cfg is None or cfg["simd_available"][0] == "scalar"
        True
    """
    try:
        import torchsat

        cfg = dict(torchsat._C.build_config())
    except Exception:  # noqa: BLE001 - the extension may not be built yet
        return None
    supported = cfg["simd_supported"]
    return {
        "simd": cfg["simd"],
        "simd_supported": supported,
        "simd_cpu": cfg.get("simd_cpu", supported),
        "simd_available": list(SIMD_LEVELS[: SIMD_LEVELS.index(supported) + 1]),
    }


def simd_levels(arg: str | None = None) -> list[str]:
    """Return the SIMD levels a ``--simd`` value asks for, lowest first.

    Args:
        arg: ``None`` (the level in use now, i.e. today's single run), ``"all"`` (every level
            torchsat may use on this CPU, ``"scalar"`` up to ``simd_supported``) or one level
            name from :data:`SIMD_LEVELS`.

    Returns:
        The levels to measure; empty when ``arg`` is ``None`` and torchsat is not importable
        (the peers are still measured).

    Raises:
        ValueError: if ``arg`` names an unknown level or one this CPU (or ``TORCHSAT_SIMD``)
            does not allow, or is not ``None`` while torchsat is not importable. The message
            says what the CPU supports.

    Example:
        >>> levels = simd_levels("all")
        >>> levels[0], simd_levels("scalar")
        ('scalar', ['scalar'])
    """
    cfg = simd_config()
    if cfg is None:
        if arg is None:
            return []
        raise ValueError(f"{arg!r} cannot be measured: torchsat's extension is not importable")
    if arg is None:
        return [cfg["simd"]]
    if arg == "all":
        return list(cfg["simd_available"])
    if arg not in SIMD_LEVELS:
        raise ValueError(f"unknown SIMD level {arg!r}: expected one of {', '.join(SIMD_LEVELS)} or all")
    if arg not in cfg["simd_available"]:
        cap = ""
        if cfg["simd_supported"] != cfg["simd_cpu"]:
            cap = f", capped to {cfg['simd_supported']!r} by TORCHSAT_SIMD={os.environ.get('TORCHSAT_SIMD', '?')}"
        raise ValueError(
            f"{arg!r} is not supported here: this CPU ({_cpu_model()}) supports up to {cfg['simd_cpu']!r}{cap}; "
            f"choose from {', '.join(cfg['simd_available'])} or all"
        )
    return [arg]


def add_simd_argument(parser: argparse.ArgumentParser) -> None:
    """Add the ``--simd LEVEL|all`` option every benchmark takes (checked by :func:`resolve_simd`).

    Args:
        parser: the script's parser.

    Example:
        >>> p = argparse.ArgumentParser()
        >>> add_simd_argument(p)
        >>> p.parse_args(["--simd", "all"]).simd
        'all'
    """
    parser.add_argument(
        "--simd",
        metavar="LEVEL|all",
        choices=[*SIMD_LEVELS, "all"],
        default=None,
        help="torchsat SIMD level to measure (scalar, avx2, avx512f), or all: every level this CPU "
        "supports, scalar first, one report block each (default: the level in use, i.e. the best "
        "supported one unless TORCHSAT_SIMD caps it)",
    )


def resolve_simd(parser: argparse.ArgumentParser, value: str | None) -> list[str]:
    """Return :func:`simd_levels` of a parsed ``--simd`` value, or exit with an argparse error.

    Args:
        parser: the script's parser (its ``error`` prints the usage and exits with status 2).
        value: ``args.simd``.

    Returns:
        The levels to measure, lowest first.

    Example:
        >>> resolve_simd(argparse.ArgumentParser(), "scalar")
        ['scalar']
    """
    try:
        return simd_levels(value)
    except ValueError as exc:
        parser.error(f"argument --simd: {exc}")
    raise AssertionError("unreachable")  # parser.error exits


@contextlib.contextmanager
def simd(level: str | None) -> Iterator[str | None]:
    """Run a block with torchsat forced onto one SIMD level; restore the previous level on exit.

    Args:
        level: a name from :data:`SIMD_LEVELS`; ``None`` leaves the level alone (no torchsat).

    Yields:
        ``level``.

    Raises:
        RuntimeError: if this CPU (or ``TORCHSAT_SIMD``) does not allow ``level``.

    Example:
        >>> before = simd_config()
        >>> with simd("scalar"):
        ...     simd_config()["simd"]
        'scalar'
        >>> simd_config() == before
        True
    """
    if level is None:
        yield None
        return
    from torchsat import _C

    previous = _C.set_simd(level)
    try:
        yield level
    finally:
        _C.set_simd(previous)


def level_title(title: str, level: str | None, threads: int | None = None) -> str:
    """Return a report block's title naming the SIMD level (and the thread count, where one).

    Args:
        title: what the block shows.
        level: the SIMD level the block measured (``None``: torchsat not importable).
        threads: the block's thread count, or ``None`` when the table has a threads column.

    Returns:
        e.g. ``"Median times — SIMD avx2, 2 threads"``.

    Example:
        >>> level_title("Median times", "avx2", 2)
        'Median times — SIMD avx2, 2 threads'
    """
    text = f"{title} — SIMD {level or 'n/a'}"
    if threads is not None:
        text += f", {threads} thread{'s' if threads != 1 else ''}"
    return text
