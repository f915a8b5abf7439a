"""The generated documents match what they are generated from."""

from __future__ import annotations

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _gen_docs():
    spec = importlib.util.spec_from_file_location("gen_docs", ROOT / "scripts" / "gen_docs.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_benchmarks_page_is_current():
    gen = _gen_docs()
    assert (ROOT / "docs" / "benchmarks.md").read_text() == gen.render(), (
        "docs/benchmarks.md does not match benchmarks/results/: run python scripts/gen_docs.py")


def test_benchmarks_page_names_every_results_file():
    text = (ROOT / "docs" / "benchmarks.md").read_text()
    files = sorted((ROOT / "benchmarks" / "results").glob("*/*/*.json"))
    assert files, "no benchmark results are shipped"
    for f in files:
        assert f.relative_to(ROOT).as_posix() in text
