#!/usr/bin/env bash
# Packaging smoke test: build an sdist and a wheel, install the wheel into a fresh virtual
# environment and check that it imports and computes the right thing there.
#
#   scripts/wheel_smoke.sh            # uses .venv/bin/python to build; artefacts go to dist/
#
# Steps:
#   1. `python -m build --no-isolation` with .venv's torch (the extension must be compiled against
#      the torch it runs with): an sdist, and a wheel built from the source tree, which reuses the
#      objects of the development build in build/ (see setup.py) instead of compiling everything
#      again from the unpacked sdist.
#   2. Check the sdist lists every csrc/**/*.{cpp,h}, the package data and the metadata files (so
#      a file missing from MANIFEST.in fails here rather than on a user's machine), and the wheel
#      holds the compiled extension and py.typed.
#   3. A fresh venv in a temporary directory gets torch==2.13.0 (from the local wheel cache pip is
#      configured with), the numpy and kornia pins of requirements.txt, and the wheel (--no-deps).
#   4. From outside the source tree: import, `python -m torchsat`, sat and box_filter against a
#      cumsum computation in float64, torchsat.nn.BoxFilter2d, py.typed.
#
# Environment: PYTHON (build interpreter, default .venv/bin/python), DIST (output dir, default dist),
# SKIP_BUILD=1 reuses the sdist and wheel already in DIST, KEEP_VENV=1 keeps the temporary venv
# and prints its path.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$(pwd)
PY=${PYTHON:-$ROOT/.venv/bin/python}
DIST=${DIST:-$ROOT/dist}
t0=$(date +%s)
phase() { echo "[wheel_smoke] $(($(date +%s) - t0)) s: $*"; }

TMP=$(mktemp -d "${TMPDIR:-/tmp}/torchsat-wheel-smoke.XXXXXX")
cleanup() {
  if [ "${KEEP_VENV:-0}" = 1 ]; then echo "[wheel_smoke] kept $TMP"; else rm -rf "$TMP"; fi
}
trap cleanup EXIT

# --- 1. build -------------------------------------------------------------------------------
for f in README.md LICENSE MANIFEST.in requirements.txt torchsat/py.typed; do
  [ -f "$f" ] || { echo "[wheel_smoke] FAIL: $f is missing from the source tree (the sdist must ship it)"; exit 1; }
done
if [ "${SKIP_BUILD:-0}" != 1 ]; then
  mkdir -p "$DIST"
  rm -f "$DIST"/torchsat-*.tar.gz "$DIST"/torchsat-*.whl
  phase "building sdist and wheel into $DIST"
  { "$PY" -m build --no-isolation --sdist --outdir "$DIST" . &&
    "$PY" -m build --no-isolation --wheel --outdir "$DIST" .; } >"$TMP/build.log" 2>&1 || {
    tail -n 60 "$TMP/build.log"; echo "[wheel_smoke] FAIL: python -m build (log above)"; exit 1; }
fi
SDIST=$(ls "$DIST"/torchsat-*.tar.gz)
WHEEL=$(ls "$DIST"/torchsat-*.whl)
phase "built $(basename "$SDIST") and $(basename "$WHEEL")"

# --- 2. contents ----------------------------------------------------------------------------
"$PY" - "$SDIST" "$WHEEL" <<'EOF'
import glob
import sys
import tarfile
import zipfile

sdist, wheel = sys.argv[1:3]
with tarfile.open(sdist) as tar:
    # Strip the leading "torchsat-X.Y.Z/".
    names = {n.split("/", 1)[1] for n in tar.getnames() if "/" in n}
want = sorted(glob.glob("csrc/**/*.cpp", recursive=True) + glob.glob("csrc/**/*.h", recursive=True))
want += [p for p in glob.glob("torchsat/data/*")]
want += ["README.md", "LICENSE", "requirements.txt", "requirements-dev.txt", "setup.py", "pyproject.toml",
         "MANIFEST.in", "torchsat/py.typed", "torchsat/__init__.py"]
missing = [p for p in want if p not in names]
if not any(p.startswith("csrc/") for p in want):
    missing.append("csrc/**/*.cpp (none found in the source tree)")
stray = sorted(n for n in names if n.endswith((".so", ".o", ".pyc")))
with zipfile.ZipFile(wheel) as whl:
    wnames = whl.namelist()
ext = [n for n in wnames if n.startswith("torchsat/_C") and n.endswith(".so")]
wmissing = [p for p in ("torchsat/py.typed", "torchsat/__init__.py") if p not in wnames]
if missing or stray or not ext or wmissing:
    print("sdist misses:", missing, "| sdist has build products:", stray)
    print("wheel extension:", ext, "| wheel misses:", wmissing)
    sys.exit("[wheel_smoke] FAIL: distribution contents")
print(f"[wheel_smoke] sdist: {len(names)} entries, all {len(want)} required files present; "
      f"wheel: {len(wnames)} entries, extension {ext[0]}")
EOF

# --- 3. fresh venv --------------------------------------------------------------------------
phase "creating a fresh venv in $TMP/venv"
"$PY" -m venv "$TMP/venv"
VPY="$TMP/venv/bin/python"
PINS=$(grep -E '^(numpy|kornia)\b' requirements.txt | tr '\n' ' ')
# pip's notes about configured index folders that do not exist are noise here; errors still show.
# --no-compile: no .pyc for torch's thousands of modules (about half of its install time); the
# few interpreters below compile what they import.
vpip() {
  "$VPY" -m pip install --quiet --no-compile "$@" 2>&1 | { grep -v "is ignored: it is neither a file nor a directory" || true; }
  return "${PIPESTATUS[0]}"
}
vpip torch==2.13.0
phase "installed torch==2.13.0"
# shellcheck disable=SC2086  # word splitting of the pins is intended
vpip torch==2.13.0 $PINS
vpip --no-deps "$WHEEL"
phase "installed $PINS and the wheel"

# --- 4. smoke test, from outside the source tree ---------------------------------------------
cd "$TMP"
"$VPY" -m torchsat | tee "$TMP/about.txt"
VERSION=$(basename "$WHEEL" | cut -d- -f2)
grep -qF "$VERSION" "$TMP/about.txt" || {
  echo "[wheel_smoke] FAIL: python -m torchsat did not print the version $VERSION"; exit 1; }
"$VPY" - <<'EOF'
import os
import sys

import torch
import torch.nn.functional as F

import torchsat

here = os.path.dirname(torchsat.__file__)
assert os.path.realpath(here).startswith(os.path.realpath(sys.prefix)), (
    f"torchsat imported from {here}, not from the fresh venv {sys.prefix}")
print("torchsat", torchsat.__version__, "from", here)

g = torch.Generator().manual_seed(0)
x = torch.rand(2, 3, 17, 23, dtype=torch.float64, generator=g)
table = torchsat.sat(x)
ref = F.pad(x.cumsum(-1).cumsum(-2), (1, 0, 1, 0))
err = (table - ref).abs().max().item()
assert table.shape == (2, 3, 18, 24) and err < 1e-12, f"sat vs cumsum: shape {tuple(table.shape)}, err {err}"

# (2k+1)^2 box (radius k + 0.5), zeros outside, as four reads of a cumsum table of the padded image.
k = 2
p = F.pad(F.pad(x, (k, k, k, k)).cumsum(-1).cumsum(-2), (1, 0, 1, 0))
n = 2 * k + 1
box = (p[..., n:, n:] - p[..., :-n, n:] - p[..., n:, :-n] + p[..., :-n, :-n]) / n**2
for dtype, tol in ((torch.float64, 1e-12), (torch.float32, 1e-6)):
    out = torchsat.box_filter(x.to(dtype), k + 0.5, border="zero")
    err = (out.double() - box).abs().max().item()
    assert out.dtype == dtype and out.shape == x.shape and err < tol, f"box_filter {dtype}: err {err}"
from torchsat.nn import BoxFilter2d  # noqa: E402

assert torch.equal(BoxFilter2d(k + 0.5, border="zero")(x), torchsat.box_filter(x, k + 0.5, border="zero"))
assert os.path.isfile(os.path.join(here, "py.typed")), "py.typed missing from the installed package"
print("[wheel_smoke] sat and box_filter match the cumsum computation; torchsat.nn and py.typed present")
EOF
phase "OK"
