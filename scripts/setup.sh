#!/usr/bin/env bash
# Creates .venv (if missing) and installs erpo-torchrl into it, with the test extras
# (EXTRAS, default "dev"; scripts/test.sh adds "ray", so that the Ray tests run).
# torch is installed first at a version torchrl supports, so that pip does not pick the
# newest torch for the package's open range. Set TORCH_SPEC to choose another build or version,
# e.g. TORCH_SPEC="torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu".
# pip's output goes to .venv/setup.log; it is printed if the set-up fails.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PYTHON" -m venv .venv
fi
log=.venv/setup.log
{
  .venv/bin/python -m pip install --quiet --upgrade pip
  if ! .venv/bin/python -c "import torch" >/dev/null 2>&1; then
    # shellcheck disable=SC2086
    .venv/bin/python -m pip install --quiet ${TORCH_SPEC:-torch==2.13.0}
  fi
  # the versions the whole test suite is run with (pyproject.toml states the range that works)
  .venv/bin/python -m pip install --quiet -e ".[${EXTRAS:-dev}]" -c scripts/tested-versions.txt
} >"$log" 2>&1 || { cat "$log" >&2; echo "set-up failed (log: $log)" >&2; exit 1; }
