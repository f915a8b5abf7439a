"""Peak resident memory of one call, measured in a fresh subprocess (the benchmarks' memory tables).

A child process makes its inputs, warms up, then calls :func:`peak_extra_kib`: it resets the
kernel's peak-RSS counter (writes ``5`` to ``/proc/self/clear_refs``), runs the forward, reads
``VmHWM`` from ``/proc/self/status``, runs the backward and reads it again. "Peak extra" is
``VmHWM`` minus the RSS just before the forward: every byte the call made resident (outputs,
saved tensors, gradients, temporaries, whichever allocator they came from), not counting the
inputs. Where ``clear_refs`` is not writable it falls back to ``ru_maxrss`` minus the RSS before
the call, which can only under-report; ``method_used`` says which was used.
"""

from __future__ import annotations

import json
import re
import resource
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from _tables import progress


def status_kib(field: str) -> int:
    """A ``kB`` field of ``/proc/self/status`` (``VmRSS``, ``VmHWM``), in KiB."""
    m = re.search(rf"^{field}:\s+(\d+) kB", Path("/proc/self/status").read_text(), re.M)
    if m is None:
        raise RuntimeError(f"/proc/self/status has no {field}")
    return int(m.group(1))


def peak_extra_kib(forward: Callable[[], Any], backward: Callable[[Any], Any] | None) -> dict[str, Any]:
    """Run ``forward()`` (then ``backward(out)``) and measure the resident memory they add.

    Args:
        forward: the call to measure, on inputs that already exist.
        backward: what to run on the forward's result (``None``: forward only).

    Returns:
        ``{"rss_before_kib", "fwd_extra_kib", "fwd_retained_kib", "fwdbwd_extra_kib",
        "method_used"}``: peaks above the RSS before the call, and the RSS still held after the
        forward (output + tensors saved for backward); ``fwdbwd_extra_kib`` is None without a
        backward.
    """
    try:
        Path("/proc/self/clear_refs").write_text("5")
        how = "VmHWM after clear_refs"

        def peak_kib() -> int:
            return status_kib("VmHWM")
    except OSError:
        how = "ru_maxrss"

        def peak_kib() -> int:
            return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss

    before = status_kib("VmRSS")
    out = forward()
    fwd = peak_kib() - before
    retained = status_kib("VmRSS") - before  # the output plus what autograd saved
    fwdbwd = None
    if backward is not None:
        backward(out)
        fwdbwd = peak_kib() - before
    return {
        "rss_before_kib": before,
        "fwd_extra_kib": fwd,
        "fwd_retained_kib": retained,
        "fwdbwd_extra_kib": fwdbwd,
        "method_used": how,
    }


def run_children(script: str, specs: list[dict[str, Any]], *, desc: str = "memory") -> list[dict[str, Any]]:
    """Run ``script --memory-child SPEC`` for every spec, each in its own subprocess.

    Args:
        script: the benchmark script, whose ``--memory-child`` prints one JSON line of results.
        specs: case descriptions (JSON-serialisable).
        desc: progress-bar label.

    Returns:
        The specs, each updated with the child's result (or ``error``: its last stderr line).
    """
    out = []
    for spec in progress(specs, desc=desc):
        cmd = [sys.executable, script, "--memory-child", json.dumps(spec)]
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, check=False)
        row = dict(spec)
        if proc.returncode == 0:
            row.update(json.loads(proc.stdout.strip().splitlines()[-1]))
        else:
            row["error"] = (proc.stderr.strip().splitlines() or ["?"])[-1]
        out.append(row)
    return out
