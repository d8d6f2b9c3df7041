#!/usr/bin/env bash
# Builds the C++ unit tests (tests/cpp, GoogleTest) into build/cpp_tests/diffcloth_cpp_tests.
# Idempotent: configures once (CMake, Ninja), then rebuilds only what changed (ninja's no-op
# when nothing did). Needs cmake, ninja, g++ and the Debian packages libgtest-dev,
# libeigen3-dev, libsuitesparse-dev and libopenblas-dev. Jobs: MAX_JOBS (default 1).
# Prints the build log only when the build fails.
set -euo pipefail
cd "$(dirname "$0")/.."

BUILD=build/cpp_tests
LOG="$BUILD/build.log"
mkdir -p "$BUILD"

if [ ! -f /usr/include/gtest/gtest.h ]; then
  echo "[build_cpp_tests] GoogleTest is missing: apt-get install libgtest-dev" >&2
  exit 1
fi
if [ ! -f "$BUILD/build.ninja" ]; then
  if ! cmake -S tests/cpp -B "$BUILD" -G Ninja -DCMAKE_BUILD_TYPE=Release >"$LOG" 2>&1; then
    cat "$LOG" >&2
    rm -f "$BUILD/build.ninja"
    exit 1
  fi
fi
if ! ninja -C "$BUILD" -j "${MAX_JOBS:-1}" diffcloth_cpp_tests >"$LOG" 2>&1; then
  cat "$LOG" >&2
  exit 1
fi
