"""examples/glossy_reflections.py and examples/fit_roughness.py end to end, at tiny sizes."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import OpenImageIO as oiio

ROOT = Path(__file__).resolve().parents[1]


def run(script: str, *args: str) -> str:
    proc = subprocess.run(
        [sys.executable, str(ROOT / "examples" / script), *args],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stderr
    return proc.stdout


def read(path: Path) -> np.ndarray:
    buf = oiio.ImageBuf(str(path))
    assert not buf.has_error, buf.geterror()
    return np.asarray(buf.get_pixels(oiio.FLOAT))


def test_glossy_reflections_example(tmp_path: Path) -> None:
    out = run(
        "glossy_reflections.py",
        *("--width", "96", "--height", "64", "--face-size", "32", "--frames", "2", "--mipmap", "--boxes", "2"),
        *("--out", str(tmp_path / "out"), "--docs", str(tmp_path / "docs" / "g.png")),
    )
    assert "SAT rebuild + lookups:" in out and "fps" in out
    exr, png = read(tmp_path / "out" / "glossy_spheres.exr"), read(tmp_path / "out" / "glossy_spheres.png")
    assert exr.shape == (64, 96, 3) and png.shape == (64, 96, 3)
    assert np.isfinite(exr).all() and exr.min() >= -1e-3 and exr.max() > 1
    np.testing.assert_array_equal(read(tmp_path / "docs" / "g.png"), png)
    assert (tmp_path / "out" / "glossy_spheres_mipmap.png").is_file()
    # the mirror-like sphere (top left) is sharper than the roughest (top right): more local contrast
    # (1.8x with the default tents, whose half-width is at least a texel of these 32² faces; 2x+ with boxes)
    gray = exr.mean(-1)
    sharp, rough = gray[8:26, 10:26], gray[8:26, 70:86]
    assert np.abs(np.diff(sharp, axis=1)).mean() > 1.5 * np.abs(np.diff(rough, axis=1)).mean()


def test_glossy_reflections_help() -> None:
    assert "--face-size" in run("glossy_reflections.py", "--help")


def test_fit_roughness_example(tmp_path: Path) -> None:
    out = run(
        "fit_roughness.py",
        *("--size", "32", "--views", "2", "--face-size", "32", "--texture", "4", "--steps", "25"),
        *("--out", str(tmp_path), "--figure", str(tmp_path / "fig.png")),
    )
    lines = [ln for ln in out.splitlines() if ln.startswith("loss ")]
    assert lines, out
    start, end = (float(v) for v in lines[0].split()[1:4:2])
    assert end < 0.5 * start  # the loss falls
    for name in ("target", "before", "after"):
        assert read(tmp_path / f"fit_roughness_{name}.png").shape == (32, 32, 3)
    assert read(tmp_path / "fig.png").shape == (48, 96, 3)
