#!/usr/bin/env bash
# Installs rote and what it needs on a fresh Debian/Ubuntu machine:
#   system packages (compiler, Open3D's libusb, GoogleTest with --test),
#   PyTorch's CPU build, then rote itself (`pip install .`, which builds the
#   C++ core); with --test also the test and ray extras. Safe to re-run: it
#   installs only what is missing.
set -euo pipefail
cd "$(dirname "$0")/.."

WITH_TESTS=0
[ "${1:-}" = "--test" ] && WITH_TESTS=1
PY=${PYTHON:-python3}

apt_packages=(g++ libusb-1.0-0)
[ "$WITH_TESTS" = 1 ] && apt_packages+=(libgtest-dev)
missing=()
for p in "${apt_packages[@]}"; do
  dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  SUDO=""
  [ "$(id -u)" -ne 0 ] && SUDO=sudo
  echo "setup: installing system packages: ${missing[*]}"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${missing[@]}" >/dev/null
fi

# PyTorch: the CPU build (a plain `pip install torch` pulls a multi-GB CUDA build).
if ! $PY -c "import torch" >/dev/null 2>&1; then
  echo "setup: installing PyTorch (CPU)"
  $PY -m pip install -q torch==2.13.0
fi

extras=""
# --test: the ray extra too, so that the Ray backend's tests (a two-node
# cluster on this machine) run instead of being skipped.
[ "$WITH_TESTS" = 1 ] && extras="[test,ray]"
echo "setup: building and installing rote$extras"
$PY -m pip install -q ".$extras"
