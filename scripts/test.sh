#!/usr/bin/env bash
# Set up the environment (first run only) and run the whole test suite. Extra arguments go to pytest.
GHOST_SYSTEM_DEPS=chromium source "$(dirname "$0")/env.sh"
exec python -m pytest -q "$@"
