#!/usr/bin/env bash
# One-time set-up: a virtual environment in .venv with the project, its dev extras (the tests, the tune and
# slurm extras) and the tested versions of everything else (constraints.txt). Run it again and it only checks.
#
#   bash scripts/setup.sh                 # torch's CPU build
#   bash scripts/setup.sh --cuda 12.6     # torch's build for CUDA 12.6, from PyTorch's cu126 wheel index
#
# torch is installed first, as an explicit build, so that the project's `torch>=2.3,<3` finds it satisfied and
# pulls nothing else (a plain `pip install torch` takes PyPI's CUDA build, several GB). The CPU build is taken
# from where pip already finds it (a local wheel directory or index of pip's configuration) and else from
# PyTorch's CPU wheel index.
set -euo pipefail
cd "$(dirname "$0")/.."

TORCH_VERSION=2.13.0
TORCH_INDEX=https://download.pytorch.org/whl
cuda=""
usage() { sed -n '2,6p' "$0" | sed 's/^# \{0,1\}//'; }
while [ $# -gt 0 ]; do
    case "$1" in
        --cuda) [ $# -ge 2 ] || { echo "setup.sh: --cuda needs a CUDA version, e.g. --cuda 12.6" >&2; exit 2; }
                cuda="$2"; shift 2 ;;
        --cuda=*) cuda="${1#--cuda=}"; shift ;;
        -h|--help) usage; exit 0 ;;
        *) echo "setup.sh: unknown argument '$1'" >&2; usage >&2; exit 2 ;;
    esac
done
if [ -n "$cuda" ] && ! [[ "$cuda" =~ ^[0-9]+\.[0-9]+$ ]]; then
    echo "setup.sh: --cuda $cuda: expected a CUDA version such as 12.6" >&2
    exit 2
fi

[ -x .venv/bin/python ] || python3 -m venv .venv
pip=(.venv/bin/python -m pip)
"${pip[@]}" install -q --upgrade pip
if [ -n "$cuda" ]; then
    build="cu${cuda//./}"
    "${pip[@]}" install -q "torch==${TORCH_VERSION}+${build}" --index-url "${TORCH_INDEX}/${build}"
elif ! found=$("${pip[@]}" install -q "torch==${TORCH_VERSION}+cpu" 2>&1); then
    echo "setup.sh: torch==${TORCH_VERSION}+cpu is not where pip looks (${found##*$'\n'}): PyTorch's CPU index" >&2
    "${pip[@]}" install -q "torch==${TORCH_VERSION}+cpu" --index-url "${TORCH_INDEX}/cpu" \
        --extra-index-url https://pypi.org/simple
fi
"${pip[@]}" install -q -e ".[dev]" -c constraints.txt
