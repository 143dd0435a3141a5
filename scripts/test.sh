#!/usr/bin/env bash
# Set up the environment (first run only) and run the whole test suite. Extra arguments go to pytest.
GHOST_SYSTEM_DEPS="chromium g++ libllvm19" source "$(dirname "$0")/env.sh"
ADAPTERS_STAMP="$VENV/.ghost-real-adapters"
if [ ! -f "$ADAPTERS_STAMP" ] || [ tests/real-adapters.txt -nt "$ADAPTERS_STAMP" ]; then
  python -m pip install --quiet --no-deps -r tests/real-adapters.txt
  touch "$ADAPTERS_STAMP"
fi
exec python -m pytest -q "$@"
