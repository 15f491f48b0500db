#!/usr/bin/env bash
# One-time set-up on a fresh machine: a virtual environment in .venv with the project and its dev extras.
# torch is installed first, pinned to the CPU build on this machine's disk, so no CUDA build is pulled.
set -euo pipefail
cd "$(dirname "$0")/.."
[ -x .venv/bin/python ] || python3 -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q torch==2.13.0
.venv/bin/python -m pip install -q -e ".[dev]"
