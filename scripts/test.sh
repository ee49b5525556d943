#!/usr/bin/env bash
# Sets everything up on a fresh machine (CPython 3.11 + a Rust toolchain) and runs the whole test suite:
# Rust unit tests, lint and type checks, then pytest (the default selection, then the slow tests).
# Usage: bash scripts/test.sh [pytest args...]   (with arguments, only `pytest ARGS` runs after the checks)
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
if [ ! -x "$VENV/bin/python" ]; then
  python3 -m venv "$VENV"
fi
"$VENV/bin/python" -m pip install -q --upgrade pip
# Editable install: builds the Rust extension (release profile) and installs every extra the tests use.
"$VENV/bin/python" -m pip install -q -e '.[all]'
export PATH="$PWD/$VENV/bin:$PATH"

echo "== cargo test / clippy"
cargo test -q -p pointproc
cargo test -q -p urstream
cargo clippy -q -p urstream --all-targets -- -D warnings
cargo clippy -q -p pointproc --all-targets -- -D warnings
cargo clippy -q -p pointproc --all-targets --features python -- -D warnings

echo "== ruff / mypy / stubtest"
ruff check python tests benches
ruff format --check python tests benches
mypy
python -m mypy.stubtest metadp_deploy._pointproc

echo "== pytest"
if [ "$#" -gt 0 ]; then
  python -m pytest "$@"
else
  # The default selection (fast; not slow, gpu or hardware), then the slow tests (a few minutes more).
  python -m pytest
  python -m pytest -m "slow and not gpu and not hardware"
fi
