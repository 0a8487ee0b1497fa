#!/usr/bin/env bash
# The test suite: set-up (as scripts/setup.sh --test), the style and layer
# checks (scripts/lint.sh), the C++ unit tests through ctest, then pytest
# against the installed package.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}

bash scripts/setup.sh --test

bash scripts/lint.sh

echo "== C++ unit tests (ctest)"
cmake -S . -B build/ctest -DROTE_BUILD_TESTS=ON -DROTE_BUILD_PYTHON=OFF -DCMAKE_BUILD_TYPE=Release >/dev/null
cmake --build build/ctest -j "$(nproc)" >/dev/null
ctest --test-dir build/ctest --output-on-failure -j "$(nproc)" | tail -n 3

echo "== Python tests (pytest)"
# Run from tests/ so that `import rote` is the installed package, not the
# source folder (which has no compiled module).
cd tests && $PY -m pytest -q "$@"
