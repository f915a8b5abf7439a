"""examples/guided_filter.py end to end on the shipped courtyard map."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import OpenImageIO as oiio

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "examples" / "guided_filter.py"


def test_guided_example(tmp_path: Path) -> None:
    spec = importlib.util.spec_from_file_location("guided_filter_example", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    out = tmp_path / "guided.png"
    result = module.main(["--out", str(out), "--docs", "", "--radius", "3"])
    # the guided filter removes most of the noise, and keeps more detail than a box of the same size
    assert result["rms_guided"] < 0.6 * result["rms_noisy"]
    assert result["rms_guided"] < result["rms_box"]
    buf = oiio.ImageBuf(str(out))
    assert not buf.has_error and buf.spec().nchannels == 3
