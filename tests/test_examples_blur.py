"""examples/spatially_varying_blur.py end to end, at a tiny size."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest
import torch

import torchsat
from torchsat import io as tio

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "examples" / "spatially_varying_blur.py"


def load_example():  # noqa: ANN201 - a module object
    spec = importlib.util.spec_from_file_location("spatially_varying_blur", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def read_png(path: Path) -> np.ndarray:
    buf = oiio.ImageBuf(str(path))
    assert not buf.has_error, buf.geterror()
    return np.asarray(buf.get_pixels(oiio.UINT8))


@pytest.mark.parametrize("mode", ["dof", "radial"])
def test_blur_example_end_to_end(tmp_path: Path, mode: str, capsys: pytest.CaptureFixture[str]) -> None:
    example = load_example()
    out, docs = tmp_path / "out" / "blur.png", tmp_path / "docs" / "blur.png"
    argv = [
        "--input",
        "pattern",
        "--width",
        "40",
        "--height",
        "24",
        "--mode",
        mode,
        "--max-radius",
        "5",
        "--repeat",
        "1",
    ]
    timings = example.main([*argv, "--out", str(out), "--docs", str(docs)])
    printed = capsys.readouterr().out
    assert "box_filter, per-pixel radius" in printed and str(out) in printed

    assert set(timings) == {"box_filter_varying_ms", "box_filter_fixed_ms", "sat_ms"}
    assert all(t > 0 for t in timings.values())
    figure = read_png(out)
    gap = 2
    assert figure.shape == (24, 3 * 40 + 2 * gap, 3)
    np.testing.assert_array_equal(read_png(docs), figure)

    # The right panel is the box filter of the left one with the middle panel's radius map.
    image = example.test_pattern(24, 40)
    radius = example.radius_map(24, 40, mode, 5.0, 0.45)
    args = example.parse_args(argv)
    expected = example.figure_panels(image, radius, torchsat.box_filter(image[None], radius)[0], args)
    expected = (expected * 255).permute(1, 2, 0).numpy()
    assert np.abs(figure - expected).max() <= 1  # 8-bit quantisation
    # The blur does something where the radius is large, and nothing where it is 0 ... 0.5.
    left = figure[:, :40].astype(int)
    assert np.abs(left - figure[:, -40:].astype(int)).max() > 20
    sharp = (radius <= 0.5).numpy()
    if sharp.any():
        np.testing.assert_array_equal(figure[:, :40][sharp], figure[:, -40:][sharp])


def test_blur_example_hdr_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    example = load_example()
    g = torch.Generator().manual_seed(3)
    hdr = torch.rand(3, 20, 30, generator=g) ** 4 * 50  # a few bright highlights
    tio.write_image(tmp_path / "in.exr", hdr, dtype=torch.float32)
    out = tmp_path / "blur.png"
    argv = ["--input", str(tmp_path / "in.exr"), "--max-radius", "3", "--repeat", "1"]
    example.main([*argv, "--out", str(out), "--docs", ""])
    assert "in.exr" in capsys.readouterr().out
    figure = read_png(out)
    assert figure.shape == (20, 3 * 30 + 2 * 2, 3)
    args = example.parse_args(argv)
    radius = example.radius_map(20, 30, "dof", 3.0, 0.45)
    expected = example.figure_panels(hdr, radius, torchsat.box_filter(hdr[None], radius)[0], args)
    assert np.abs(figure - (expected * 255).permute(1, 2, 0).numpy()).max() <= 1


def test_default_input_is_shipped() -> None:
    example = load_example()
    assert Path(str(example.DEFAULT_INPUT)).is_file()
    assert example.parse_args([]).input == str(example.DEFAULT_INPUT)


def test_radius_maps() -> None:
    example = load_example()
    dof = example.radius_map(50, 30, "dof", 8.0, 0.5)
    assert dof.shape == (50, 30) and float(dof.min()) >= 0 and float(dof.max()) <= 8.0
    assert float(dof[25].max()) < 0.2 and float(dof[0].min()) > 7.5  # sharp in the focus row
    radial = example.radius_map(50, 30, "radial", 8.0, 0.5)
    assert float(radial.max()) == pytest.approx(8.0) and float(radial[25, 15]) < 0.01
    with pytest.raises(ValueError, match="mode: expected 'dof' or 'radial', got 'tilt'"):
        example.radius_map(4, 4, "tilt", 1.0, 0.5)


def test_blur_example_help() -> None:
    proc = subprocess.run([sys.executable, str(SCRIPT), "--help"], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    assert "--max-radius" in proc.stdout and "--mode" in proc.stdout
