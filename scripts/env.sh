# Sourced by scripts/demo.sh and scripts/test.sh: create .venv once and keep it in step with pyproject.toml.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
source "$ROOT/scripts/system-deps.sh" ${GHOST_SYSTEM_DEPS:-}
VENV="${GHOST_VENV:-$ROOT/.venv}"
PY="$VENV/bin/python"
STAMP="$VENV/.ghost-installed"
if [ ! -x "$PY" ]; then
  python3 -m venv "$VENV"
fi
if [ ! -f "$STAMP" ] || [ "$ROOT/pyproject.toml" -nt "$STAMP" ]; then
  "$PY" -m pip install --quiet --upgrade pip
  # The CPU wheel of torch 2.13.0 (on disk on our machines); installing it first keeps pip from
  # resolving a multi-GB CUDA build for the plain `torch` requirement. Never torchvision.
  "$PY" -m pip install --quiet "torch==2.13.0"
  "$PY" -m pip install --quiet -e "$ROOT[test]"
  touch "$STAMP"
fi
export PATH="$VENV/bin:$PATH"
cd "$ROOT"
