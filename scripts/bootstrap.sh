#!/usr/bin/env bash
# Bootstrap a fresh machine: the Debian package for headless rendering, then .venv with pinned packages.
set -euo pipefail
cd "$(dirname "$0")/.."

if ! ldconfig -p 2>/dev/null | grep -q libOSMesa.so; then
  echo "installing libosmesa6 (headless OpenGL for rendering)"
  SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"
  $SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq libosmesa6 >/dev/null
fi

if [ ! -x .venv/bin/python ]; then
  python3 -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip
# uv installs the pinned set in parallel: 29 s here against about 150 s for pip (2026-12-23); pip stays the fallback
# where uv cannot be had or cannot install (the lock is the same either way). --compile-bytecode, as pip does by
# default: where PYTHONDONTWRITEBYTECODE is set (this machine, CI) Python never caches what it compiles, and every
# process then compiled torch's 2,352 modules again: `import torch, open_clip` took 14-16 s instead of 6-7
if .venv/bin/python -m pip install -q uv \
  && .venv/bin/uv pip install -q --compile-bytecode --python .venv/bin/python -r requirements.lock
then :
else
  echo "uv unavailable or failed: installing with pip"
  .venv/bin/python -m pip install -q -r requirements.lock
fi
.venv/bin/python -m pip install -q --no-deps --no-build-isolation -e .
# For tests/test_export_npy.py only: the reader of `export --format npy` output, checked with the real thing. It
# declares pandas<3 but reads parquet_npy folders with the pinned pandas 3 (tested), so it comes without its deps.
.venv/bin/python -m pip install -q --no-deps embedding-reader==1.8.1
touch .venv/.bootstrapped
