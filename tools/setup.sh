#!/usr/bin/env bash
# Set up lasercal in ./.venv: the system library open3d needs (libusb-1.0-0, with apt), then the package and its
# test dependencies. Safe to run again: each step is skipped when already done.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}

have_libusb() { ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; }
if ! have_libusb; then
    if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then
        echo "setup: installing libusb-1.0-0 (needed by open3d) with apt-get"
        apt-get update -qq >/dev/null 2>&1 || true
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null
    else
        echo "setup: open3d needs the system library libusb-1.0-0, which is missing." >&2
        echo "setup: run as root: apt-get install -y libusb-1.0-0   (or: sudo make setup)" >&2
        exit 1
    fi
fi

stamp=.venv/.lasercal-installed
if [ ! -x .venv/bin/python ]; then
    echo "setup: creating .venv"
    "$PYTHON" -m venv .venv
fi
# Reinstall when the dependency list changed since the last install.
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
    echo "setup: installing lasercal and its dependencies into .venv (first time: a few minutes; log in .venv/pip.log)"
    if ! { .venv/bin/python -m pip install --upgrade pip && .venv/bin/python -m pip install -e ".[test]"; } \
            > .venv/pip.log 2>&1; then
        tail -n 30 .venv/pip.log >&2
        echo "setup: pip install failed; the whole log is .venv/pip.log" >&2
        exit 1
    fi
    touch "$stamp"
fi
