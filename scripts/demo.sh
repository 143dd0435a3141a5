#!/usr/bin/env bash
# Set up the environment (first run only) and run GHOST on the bundled sample with the embedded weights.
source "$(dirname "$0")/env.sh"
exec ghost run assets/samples/rgb-imgs/*-rgb.jpg --out out/demo "$@"
