#!/usr/bin/env bash
# Set up the environment (first run only), lint, and run the whole test suite. Extra arguments go to pytest.
GHOST_SYSTEM_DEPS="chromium g++ libllvm19" source "$(dirname "$0")/env.sh"
ADAPTERS_STAMP="$VENV/.ghost-real-adapters"
if [ ! -f "$ADAPTERS_STAMP" ] || [ tests/real-adapters.txt -nt "$ADAPTERS_STAMP" ]; then
  python -m pip install --quiet --no-deps -r tests/real-adapters.txt
  touch "$ADAPTERS_STAMP"
fi
# Lint and formatting first (a second or two): the tree passes `ruff check` and `ruff format --check`.
python -m ruff check --quiet . && python -m ruff format --check --quiet .
exec python -m pytest -q "$@"
