#!/usr/bin/env bash
# constraints.txt from the virtual environment scripts/setup.sh made (.venv): the version of every installed
# package but torch (scripts/setup.sh chooses its build) and the project itself. Run it after a change of the
# dependencies in pyproject.toml, in a fresh .venv (rm -rf .venv && bash scripts/setup.sh, with the old
# constraints.txt emptied first if they conflict), and commit the result.
set -euo pipefail
cd "$(dirname "$0")/.."
{
    echo "# The tested versions of every package of the dev install but torch and the project (pip freeze),"
    echo "# applied by scripts/setup.sh (and so by .ci/run) as pip constraints: a new release of a dependency"
    echo "# changes nothing until this file does. torch's version and build are scripts/setup.sh's (--cuda)."
    echo "# Written by scripts/freeze_constraints.sh."
    .venv/bin/python -m pip freeze --exclude-editable | grep -v -i -E '^(torch|nebp-lightning)=='
} > constraints.txt.new
mv constraints.txt.new constraints.txt
echo "constraints.txt: $(grep -c -v '^#' constraints.txt) packages"
