#!/usr/bin/env bash
# Developer build: the C++ core, its unit tests and rote._core in build/dev,
# with the module copied into rote/ so that `PYTHONPATH=. pytest` uses it.
set -euo pipefail
cd "$(dirname "$0")/.."
BUILD=${ROTE_DEV_BUILD:-build/dev}
cmake -S . -B "$BUILD" -G Ninja -DROTE_BUILD_TESTS=ON -DCMAKE_BUILD_TYPE=Release \
  -Dpybind11_DIR="$(python3 -m pybind11 --cmakedir)" -DPython_EXECUTABLE="$(command -v python3)" >/dev/null
cmake --build "$BUILD" -j "$(nproc)"
# Copy then rename: overwriting a loaded .so in place crashes running tests.
for so in "$BUILD"/_core*.so; do
  cp "$so" "rote/.$(basename "$so").tmp.$$"
  mv -f "rote/.$(basename "$so").tmp.$$" "rote/$(basename "$so")"
done
