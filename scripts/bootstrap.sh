#!/usr/bin/env bash
# Create .venv (project-local), install pinned dependencies and build torchsat in place.
# Safe to rerun: a second run only rebuilds what changed.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
.venv/bin/python -m pip install --quiet --upgrade pip setuptools wheel ninja
# torch first and pinned: an unpinned torch pulled in by kornia would fetch a multi-GB CUDA build.
.venv/bin/python -m pip install --quiet torch==2.13.0
.venv/bin/python -m pip install --quiet torch==2.13.0 -r requirements-dev.txt
.venv/bin/python -m pip install --quiet --no-build-isolation --no-deps -e .
