#!/usr/bin/env bash
# cddrive's two commands, each doing its whole set-up on a fresh clone:
#   bash run.sh demo   generate the synthetic world and run the pipeline on it (examples/synth_pipeline.toml)
#   bash run.sh test   run the test suite
# The environment is a virtualenv in .venv (override with CDDRIVE_VENV). torch is pinned to the CPU build
# 2.13.0 first, unless a torch is already installed there (GPU users install their own torch first).
set -euo pipefail
cd "$(dirname "$0")"
VENV="${CDDRIVE_VENV:-.venv}"

setup() {
  if [ ! -x "$VENV/bin/python" ]; then
    python3 -m venv "$VENV"
  fi
  if ! "$VENV/bin/python" -c "import torch" >/dev/null 2>&1; then
    "$VENV/bin/pip" install --quiet torch==2.13.0
  fi
  "$VENV/bin/pip" install --quiet -e ".[dev]"
}

cmd="${1:-}"
[ $# -gt 0 ] && shift
case "$cmd" in
  demo)
    setup
    exec "$VENV/bin/cddrive" pipeline --config examples/synth_pipeline.toml "$@"
    ;;
  test)
    setup
    exec "$VENV/bin/python" -m pytest "$@"
    ;;
  setup)
    setup
    ;;
  *)
    echo "usage: bash run.sh demo|test|setup [args...]" >&2
    exit 2
    ;;
esac
