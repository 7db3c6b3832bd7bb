#!/usr/bin/env bash
# The whole test suite: what README.md tells a newcomer to run and what .ci/run runs.
# The tests load run directories in Python with numpy. It goes into the project's own virtual
# environment, .venv, because the system pip refuses to install packages on Debian 12 and
# Ubuntu 24.04 (PEP 668). Arguments are passed on to cargo test.
set -euo pipefail
cd "$(dirname "$0")/.."

venv=.venv

# A venv whose interpreter no longer runs (moved, or its Python removed) is made again.
if ! "$venv/bin/python3" -c "" 2>/dev/null; then
    if ! python3 -c 'import venv, ensurepip' 2>/dev/null; then
        if [ "$(id -u)" -eq 0 ] && command -v apt-get >/dev/null 2>&1; then
            echo "test.sh: python3 cannot create a virtual environment; installing python3-venv with apt-get" >&2
            DEBIAN_FRONTEND=noninteractive apt-get update -qq </dev/null >&2
            DEBIAN_FRONTEND=noninteractive apt-get install -y -qq python3-venv </dev/null >&2
        else
            echo "test.sh: python3 cannot create a virtual environment: install python3-venv (Debian, Ubuntu) and run again" >&2
            exit 1
        fi
    fi
    echo "test.sh: creating the virtual environment $venv" >&2
    rm -rf "$venv"
    python3 -m venv "$venv"
fi

# numpy (the run-directory tests load every file with it) and iceoryx2 (the Python processes),
# pinned in python/requirements.txt; installed again whenever that file changes.
requirements=python/requirements.txt
if ! cmp -s "$requirements" "$venv/.requirements" \
    || ! "$venv/bin/python3" -c 'import numpy, iceoryx2' 2>/dev/null; then
    echo "test.sh: installing $requirements into $venv" >&2
    "$venv/bin/python3" -m pip install --quiet --disable-pip-version-check --no-input \
        -r "$requirements" </dev/null
    cp "$requirements" "$venv/.requirements"
fi

# The tests call `python3`: the venv's, with numpy and iceoryx2.
PATH="$PWD/$venv/bin:$PATH"
export PATH

cargo test --workspace "$@"

# The whole suite (no arguments) ends with a one-minute soak: a realtime mission through the
# pipeline while random processes are SIGKILLed (scripts/soak.sh; an hour without --quick).
if [ $# -eq 0 ]; then
    scripts/soak.sh --quick
fi
