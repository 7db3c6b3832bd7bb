#!/usr/bin/env bash
# The whole test suite: what README.md tells a newcomer to run and what .ci/run runs.
# Installs what the tests need beyond Rust (numpy, to prove run directories load in Python).
set -euo pipefail
cd "$(dirname "$0")/.."

if ! python3 -c 'import numpy' 2>/dev/null; then
    echo "installing numpy (the run-directory check loads every file with it)" >&2
    python3 -m pip install --quiet --disable-pip-version-check numpy
fi

cargo test --workspace "$@"
