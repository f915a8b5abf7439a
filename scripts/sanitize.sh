#!/usr/bin/env bash
# Build torchsat with AddressSanitizer + UndefinedBehaviorSanitizer and run tests under it.
#
# Usage:
#   scripts/sanitize.sh                      # the core op tests (see DEFAULT_TESTS below), not torch.compile/opcheck
#   scripts/sanitize.sh tests/test_sat.py -k grad    # any pytest arguments
#   scripts/sanitize.sh tests                # the whole suite
#
# The main development build is never touched: the source tree (without .venv, build
# outputs, compiled modules and caches) is copied to a separate directory, built there with
# `TORCHSAT_SANITIZE=1 python setup.py build_ext --inplace` (-O0 -g1
# -fsanitize=address,undefined -fno-sanitize-recover=undefined, see setup.py), and pytest runs
# there with PYTHONPATH pointing at the copy. The copy's build/ directory is kept between runs,
# so a second run only recompiles the C++ files that changed.
#
# The Python interpreter is not instrumented, so the sanitizer runtimes are preloaded
# (LD_PRELOAD). Leak detection is off: CPython and torch keep allocations alive until exit by
# design, and the leak report would be all noise. Any ASan or UBSan report aborts the process,
# so a clean run is exactly "pytest exited 0".
#
# Environment:
#   TORCHSAT_SANITIZE_DIR  where to copy and build (default: ${TMPDIR:-/tmp}/torchsat-sanitize-$UID)
#   PYTHON                 interpreter (default: .venv/bin/python of this checkout)
#   MAX_JOBS               parallel compile jobs (default: number of cores)
#   ASAN_OPTIONS, UBSAN_OPTIONS   appended to the defaults below
set -euo pipefail

ROOT=$(cd "$(dirname "$0")/.." && pwd)
PY=${PYTHON:-$ROOT/.venv/bin/python}
WORK=${TORCHSAT_SANITIZE_DIR:-${TMPDIR:-/tmp}/torchsat-sanitize-$(id -u)}
DEFAULT_TESTS=(
  tests/test_sat.py tests/test_box_sample.py tests/test_box_sample_channels.py tests/test_box_filter.py
  tests/test_memory_format.py tests/test_errors.py tests/test_nonfinite.py tests/test_threads.py
  tests/test_large.py tests/test_glossy_op.py tests/test_simd.py
)

if [ ! -x "$PY" ]; then
  echo "sanitize.sh: no Python interpreter at $PY (run scripts/bootstrap.sh or set PYTHON)" >&2
  exit 2
fi
case "$WORK" in
  "$ROOT" | "$ROOT/" | / | "")
    echo "sanitize.sh: TORCHSAT_SANITIZE_DIR must not be the repository or / (got '$WORK')" >&2
    exit 2
    ;;
esac

# 1. Copy of the sources. A file whose content changed gets a fresh mtime (plain copy), an
#    unchanged one keeps its old mtime, and files gone from the checkout are removed; ninja, which
#    compares mtimes, then recompiles exactly what changed. The copy's build/ directory is kept.
echo "== copying $ROOT -> $WORK"
mkdir -p "$WORK"
STAGE=$(mktemp -d "${TMPDIR:-/tmp}/torchsat-sanitize-stage.XXXXXX")
trap 'rm -rf "$STAGE"' EXIT
WORK_REL=${WORK#"$ROOT"/}  # excluded too when the copy lives inside the checkout
tar -C "$ROOT" \
  --exclude=./.venv --exclude=./.git --exclude=./build --exclude="./$WORK_REL" \
  --exclude='*.so' --exclude='*.egg-info' --exclude=__pycache__ \
  --exclude=.pytest_cache --exclude=.hypothesis --exclude=.ruff_cache \
  -cf - . | tar -C "$STAGE" -xf -
"$PY" - "$STAGE" "$WORK" <<'PYEOF'
import filecmp
import os
import shutil
import sys

stage, work = sys.argv[1], sys.argv[2]
# Remove what the checkout no longer has (the top-level build/ stays).
for root, dirs, files in os.walk(work):
    rel = os.path.relpath(root, work)
    if rel == ".":
        dirs[:] = [d for d in dirs if d != "build"]
    for name in list(dirs) + files:
        path = os.path.join(root, name)
        if not os.path.lexists(os.path.join(stage, rel, name)):
            if os.path.isdir(path) and not os.path.islink(path):
                shutil.rmtree(path)
                dirs.remove(name)
            else:
                os.remove(path)
# Copy what is new or changed.
for root, _dirs, files in os.walk(stage):
    rel = os.path.relpath(root, stage)
    os.makedirs(os.path.join(work, rel), exist_ok=True)
    for name in files:
        src, dst = os.path.join(root, name), os.path.join(work, rel, name)
        if not os.path.isfile(dst) or not filecmp.cmp(src, dst, shallow=False):
            shutil.copyfile(src, dst)
            shutil.copymode(src, dst)
PYEOF

# 2. Sanitized in-place build inside the copy.
echo "== building with TORCHSAT_SANITIZE=1 (MAX_JOBS=${MAX_JOBS:-$(nproc)})"
(cd "$WORK" && TORCHSAT_SANITIZE=1 MAX_JOBS=${MAX_JOBS:-$(nproc)} "$PY" setup.py -q build_ext --inplace)
shopt -s nullglob
SO=("$WORK"/torchsat/_C*.so)
shopt -u nullglob
if [ ${#SO[@]} -ne 1 ]; then
  echo "sanitize.sh: expected one torchsat/_C*.so in $WORK after the build, found ${#SO[@]}" >&2
  exit 1
fi

# 3. Sanitizer runtimes: the exact libraries the extension links against, else the compiler's.
runtime() {  # $1 = asan | ubsan
  local path
  path=$(ldd "${SO[0]}" | awk -v lib="lib$1.so" 'index($1, lib) == 1 { print $3; exit }')
  if [ -z "$path" ]; then
    path=$("${CXX:-c++}" -print-file-name="lib$1.so")
  fi
  if [ ! -e "$path" ]; then
    echo "sanitize.sh: cannot find lib$1.so (got '$path')" >&2
    exit 1
  fi
  echo "$path"
}
ASAN_LIB=$(runtime asan)
UBSAN_LIB=$(runtime ubsan)
PRELOAD="$ASAN_LIB:$UBSAN_LIB"

# allocator_may_return_null=1: a deliberately huge allocation in a test becomes a Python
# MemoryError/RuntimeError (as without ASan) instead of an ASan abort.
export ASAN_OPTIONS="detect_leaks=0:allocator_may_return_null=1:abort_on_error=0:halt_on_error=1${ASAN_OPTIONS:+:$ASAN_OPTIONS}"
export UBSAN_OPTIONS="print_stacktrace=1:halt_on_error=1${UBSAN_OPTIONS:+:$UBSAN_OPTIONS}"
export PYTHONPATH="$WORK${PYTHONPATH:+:$PYTHONPATH}"
export PYTHONDONTWRITEBYTECODE=1

# 4. Check that the sanitized copy is the one imported (not the editable dev install).
echo "== preflight (LD_PRELOAD=$PRELOAD)"
(cd "$WORK" && LD_PRELOAD="$PRELOAD" "$PY" - "$WORK" <<'EOF'
import os
import sys

import torch  # noqa: F401  (loads libc10/libtorch before the extension)
import torchsat
import torchsat._C as C

work = os.path.realpath(sys.argv[1])
where = os.path.realpath(torchsat.__file__)
if not where.startswith(work + os.sep):
    sys.exit(f"sanitize.sh: imported torchsat from {where}, expected the copy in {work}")
config = C.build_config()
if not config.get("sanitize"):
    sys.exit(f"sanitize.sh: torchsat._C.build_config() reports sanitize={config.get('sanitize')!r}")
print("torchsat", config)
EOF
)

# 5. The tests.
if [ $# -eq 0 ]; then
  # torch.compile and opcheck tests check graph capture, the fake kernels and the registrations,
  # and the import test a fresh interpreter, not the C++ kernels' memory accesses (the other
  # tests in the same files run those kernels); under ASan each costs 5-25 s.
  set -- -m "not slow" -k "not compile and not opcheck and not import_without"
  for t in "${DEFAULT_TESTS[@]}"; do
    if [ -e "$WORK/$t" ]; then set -- "$@" "$t"; fi
  done
  if [ $# -eq 4 ]; then
    echo "sanitize.sh: none of the default test files exist: ${DEFAULT_TESTS[*]}" >&2
    exit 2
  fi
fi
echo "== pytest $*"
cd "$WORK"
set +e
LD_PRELOAD="$PRELOAD" "$PY" -m pytest -p no:cacheprovider -q "$@"
rc=$?
set -e
if [ $rc -eq 0 ]; then
  echo "== sanitize.sh: clean (no ASan/UBSan report, all selected tests passed)"
else
  echo "== sanitize.sh: FAILED (pytest exit status $rc; an ASan/UBSan report above aborts the run)" >&2
fi
exit $rc
