#!/usr/bin/env bash
# Developer build: the C++ core, its unit tests and rote._core in build/dev,
# with the module copied into rote/ so that `PYTHONPATH=. pytest` uses it.
set -euo pipefail
cd "$(dirname "$0")/.."
BUILD=${ROTE_DEV_BUILD:-build/dev}
cmake -S . -B "$BUILD" -G Ninja -DROTE_BUILD_TESTS=ON -DCMAKE_BUILD_TYPE=Release \
  -Dpybind11_DIR="$(python3 -m pybind11 --cmakedir)" -DPython_EXECUTABLE="$(command -v python3)" >/dev/null
cmake --build "$BUILD" -j "$(nproc)"
cp "$BUILD"/_core*.so rote/
