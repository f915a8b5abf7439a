#!/usr/bin/env bash
# Compile every C++ file under csrc/ for ARM64 (aarch64) with Debian's cross compiler, against
# the headers of the torch in this checkout's .venv, and fail on any error or warning.
#
# Usage:
#   scripts/check_aarch64.sh              # all of csrc/**/*.cpp
#   scripts/check_aarch64.sh FILE.cpp...  # only these files
#
# Nothing is linked or run: each file is checked with
#   aarch64-linux-gnu-g++ -fsyntax-only -Wall -Wno-unknown-pragmas -Werror
# plus the flags, include directories and macros that setup.py (and torch's BuildExtension)
# give the real build: -std=c++17 -fopenmp -fno-math-errno -fno-trapping-math, -I csrc,
# -DTORCHSAT_*, -DTORCH_API_INCLUDE_EXTENSION_H, -DTORCH_EXTENSION_NAME=_C. Torch's and
# Python's include directories are passed with -isystem, so warnings inside their headers do
# not count: only ours do. Torch's headers need no -march for aarch64 (the baseline armv8-a
# with NEON is what they expect). Python's headers are those of the host (x86-64) interpreter;
# pyconfig.h is the same for both LP64 Linux targets as far as a syntax check goes.
#
# -fsyntax-only parses and instantiates everything but skips the optimiser, so warnings that
# only the optimiser emits (-Wmaybe-uninitialized, -Warray-bounds, ...) are not seen; set
# AARCH64_OPT=-O3 to compile for real (-c -O3 -o /dev/null), which is several times slower.
#
# If aarch64-linux-gnu-g++ is missing, it is installed with apt-get (package
# g++-aarch64-linux-gnu); where that cannot be done (not root, no apt-get, the install fails)
# the script prints "skipped: ..." and exits 0, so CI elsewhere does not fail for lack of apt.
# Once the compiler is there, any file that fails makes the script exit 1, after printing
# one ok/FAIL line per file, a summary and the first diagnostics of each failing file.
#
# Environment:
#   AARCH64_CXX   the cross compiler (default: aarch64-linux-gnu-g++)
#   AARCH64_OPT   empty (default): -fsyntax-only; e.g. -O3: compile with -c -O3 -o /dev/null
#   PYTHON        interpreter with torch, for the include paths (default: .venv/bin/python)
#   MAX_JOBS      parallel compiles (default: number of cores)
set -euo pipefail

ROOT=$(cd "$(dirname "$0")/.." && pwd)
cd "$ROOT"
PY=${PYTHON:-$ROOT/.venv/bin/python}
CXX=${AARCH64_CXX:-aarch64-linux-gnu-g++}
JOBS=${MAX_JOBS:-$(nproc)}
OPT=${AARCH64_OPT:-}
START=$SECONDS

skip() {
  echo "check_aarch64.sh: skipped: $*"
  exit 0
}

if ! command -v "$CXX" >/dev/null 2>&1; then
  if [ "$(id -u)" != 0 ]; then
    skip "$CXX not found and not root, so it cannot be installed (apt-get install g++-aarch64-linux-gnu)"
  fi
  if ! command -v apt-get >/dev/null 2>&1; then
    skip "$CXX not found and there is no apt-get to install g++-aarch64-linux-gnu"
  fi
  echo "installing g++-aarch64-linux-gnu with apt-get ..."
  APT_LOG=$(mktemp)
  if ! { apt-get update -qq &&
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends g++-aarch64-linux-gnu; } \
    >"$APT_LOG" 2>&1; then
    tail -n 5 "$APT_LOG"
    rm -f "$APT_LOG"
    skip "apt-get could not install g++-aarch64-linux-gnu (see above)"
  fi
  rm -f "$APT_LOG"
  command -v "$CXX" >/dev/null 2>&1 || skip "g++-aarch64-linux-gnu is installed but $CXX is still not on PATH"
  echo "installed in $((SECONDS - START)) s"
fi

TARGET=$("$CXX" -dumpmachine)
case "$TARGET" in
  aarch64*) ;;
  *)
    echo "check_aarch64.sh: $CXX targets $TARGET, not aarch64" >&2
    exit 2
    ;;
esac

if [ ! -x "$PY" ]; then
  echo "check_aarch64.sh: no Python interpreter at $PY (run scripts/bootstrap.sh or set PYTHON)" >&2
  exit 2
fi
# torch's include directories exactly as torch.utils.cpp_extension gives them to the build,
# then Python's own include directory
mapfile -t INCLUDES < <("$PY" -c '
import sysconfig
from torch.utils.cpp_extension import include_paths
for p in include_paths() + [sysconfig.get_paths()["include"]]:
    print(p)
')
if [ "${#INCLUDES[@]}" -lt 2 ]; then
  echo "check_aarch64.sh: could not get torch's include paths from $PY" >&2
  exit 2
fi

FLAGS=(-std=c++17 -fvisibility=hidden -fPIC -fwrapv -DNDEBUG
  -Wall -Wno-unknown-pragmas -Werror
  -fno-math-errno -fno-trapping-math -fopenmp
  -I "$ROOT/csrc")
for inc in "${INCLUDES[@]}"; do
  FLAGS+=(-isystem "$inc")
done
FLAGS+=('-DTORCHSAT_VERSION="0.1.0"' -DTORCHSAT_OPENMP=1 -DTORCHSAT_SANITIZE=0
  -DTORCH_API_INCLUDE_EXTENSION_H -DTORCH_EXTENSION_NAME=_C)
if [ -n "$OPT" ]; then
  # shellcheck disable=SC2206  # AARCH64_OPT may hold several flags
  FLAGS+=(-c $OPT -o /dev/null)
else
  FLAGS+=(-fsyntax-only)
fi

if [ "$#" -gt 0 ]; then
  FILES=("$@")
else
  mapfile -t FILES < <(find csrc -name '*.cpp' | LC_ALL=C sort)
fi
if [ "${#FILES[@]}" -eq 0 ]; then
  echo "check_aarch64.sh: no C++ files to check" >&2
  exit 2
fi

LOGS=$(mktemp -d)
trap 'rm -rf "$LOGS"' EXIT

# one compile: worker CXX LOGDIR FLAG... FILE; prints "ok   FILE (Ns)" or "FAIL FILE (Ns)"
# and leaves the compiler's output in LOGDIR/<FILE with / as __>.log
compile_one() {
  local cxx=$1 logs=$2
  shift 2
  local file=${!#}
  local log="$logs/${file//\//__}.log" t0=$SECONDS
  if "$cxx" "$@" >"$log" 2>&1 && [ ! -s "$log" ]; then
    echo "ok   $file ($((SECONDS - t0)) s)"
  else
    echo "FAIL $file ($((SECONDS - t0)) s)"
    touch "$log.failed"
  fi
}
export -f compile_one

echo "compiling ${#FILES[@]} files for $TARGET with $("$CXX" -dumpfullversion) (${OPT:--fsyntax-only}), $JOBS at a time"
printf '%s\0' "${FILES[@]}" |
  xargs -0 -n 1 -P "$JOBS" bash -c 'compile_one "$@"' compile_one "$CXX" "$LOGS" "${FLAGS[@]}"

FAILED=()
for file in "${FILES[@]}"; do
  if [ -e "$LOGS/${file//\//__}.log.failed" ]; then FAILED+=("$file"); fi
done
echo "aarch64: $((${#FILES[@]} - ${#FAILED[@]})) ok, ${#FAILED[@]} failed, in $((SECONDS - START)) s"
if [ "${#FAILED[@]}" -gt 0 ]; then
  for file in "${FAILED[@]}"; do
    log="$LOGS/${file//\//__}.log"
    n=$(grep -c -E ': (fatal )?(error|warning):' "$log" || true)
    echo "---- $file: $n errors/warnings, the first distinct ones:"
    if [ "$n" -gt 0 ]; then
      grep -E ': (fatal )?(error|warning):' "$log" | awk '!seen[$0]++' | head -n 8
    elif [ -s "$log" ]; then
      head -n 8 "$log"
    else
      echo "(no output, but the compiler exited non-zero)"
    fi
  done
  exit 1
fi
