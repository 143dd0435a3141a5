#!/usr/bin/env bash
# Set up the environment (first run only) and serve the GHOST-Viz app on the embedded default
# (GHOST-lite + mono-lite), opened on the bundled samples: http://127.0.0.1:8080/. Extra arguments go to ghost-viz.
source "$(dirname "$0")/env.sh"
exec ghost-viz "$@"
