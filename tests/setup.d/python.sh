#!/usr/bin/env bash
# The Python binding's tests need a virtual environment with maturin (builds
# the extension module) and pytest, in target/py-venv; the recording tests
# read MCAP files with the Python mcap package and jsonschema (an
# independent reader of what `trackbus record` writes). Quiet and quick when
# they are there already; on a fresh Debian machine installs python3-venv
# first (as root, no questions asked).
set -euo pipefail
cd "$(dirname "$0")/../.."
venv=target/py-venv
py=${PYTHON:-python3}

if [ -x "$venv/bin/python" ] && "$venv/bin/python" -c 'import maturin, pytest, mcap, jsonschema' 2>/dev/null; then
    exit 0
fi

if ! command -v "$py" >/dev/null; then
    echo "python: installing python3 (Debian)"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq python3 python3-venv >/dev/null
fi
if ! "$py" -c 'import venv, ensurepip' 2>/dev/null; then
    echo "python: installing python3-venv (Debian)"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq python3-venv >/dev/null
fi

if [ ! -x "$venv/bin/python" ]; then
    rm -rf "$venv"
    "$py" -m venv "$venv"
fi
echo "python: installing maturin, pytest, mcap and jsonschema into $venv"
"$venv/bin/python" -m pip install -q --disable-pip-version-check --upgrade pip
"$venv/bin/python" -m pip install -q --disable-pip-version-check 'maturin>=1.9,<2' 'pytest>=8' 'mcap>=1.2,<2' 'jsonschema>=4'
