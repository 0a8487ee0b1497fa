#!/usr/bin/env bash
# Style and structure checks (part of scripts/test.sh, so CI runs them):
# ruff (lint and format), the import layers contract (import-linter, see
# docs/architecture.md) and clang-format on the C++ sources.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}

echo "== lint: ruff, import layers, clang-format"
$PY -m ruff check --quiet .
$PY -m ruff format --check --quiet .
# lint-imports reads the source tree, so it needs `rote` importable from here.
PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}" lint-imports --no-cache | tail -n 1
clang-format --dry-run --Werror cpp/src/*.cpp cpp/include/rote/*.hpp cpp/tests/*.cpp bindings/*.cpp bindings/*.hpp
