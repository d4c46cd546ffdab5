#!/usr/bin/env bash
# Sets up (with the ray extra: the Ray tests run, not skip), then runs the test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
EXTRAS=${EXTRAS:-dev,ray} scripts/setup.sh
exec .venv/bin/python -m pytest -q "$@"
