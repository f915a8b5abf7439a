#!/usr/bin/env bash
# Create .venv (project-local), install pinned dependencies and build torchsat in place.
# Safe to rerun: the dependencies are installed again only when a requirements file or this
# script changed (a stamp in .venv records what was installed), and the extension is compiled in
# the persistent build/ directory (see setup.py), so ninja recompiles only the C++ files that
# changed: a rerun with nothing changed takes seconds.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
STAMP=.venv/.torchsat-deps
WANT=$(cat scripts/bootstrap.sh requirements.txt requirements-dev.txt | sha256sum | cut -d' ' -f1)
if [ "$(cat "$STAMP" 2>/dev/null)" != "$WANT" ]; then
  .venv/bin/python -m pip install --quiet --upgrade pip setuptools wheel ninja
  # torch first and pinned: an unpinned torch pulled in by kornia would fetch a multi-GB CUDA build.
  .venv/bin/python -m pip install --quiet torch==2.13.0
  .venv/bin/python -m pip install --quiet torch==2.13.0 -r requirements-dev.txt
  echo "$WANT" >"$STAMP"
fi
PTH=$(compgen -G ".venv/lib/python*/site-packages/__editable__.torchsat-*.pth" | head -n 1 || true)
if [ -n "$PTH" ] && [ ! setup.py -nt "$PTH" ]; then
  # Installed already and setup.py unchanged: the package is this tree, so only the extension
  # needs rebuilding.
  MAX_JOBS=${MAX_JOBS:-$(nproc)} .venv/bin/python setup.py -q build_ext --inplace
else
  .venv/bin/python -m pip install --quiet --no-build-isolation --no-deps -e .
fi
