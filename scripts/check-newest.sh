#!/usr/bin/env bash
# What a user's plain install gets: the package built as a wheel and installed into a fresh
# virtual environment with no pins, so pip takes the newest versions pyproject.toml's ranges
# allow; then ERPO runs to convergence from that install, outside the source tree, and the
# compatibility tests run against those versions. (`pip install .` builds the same wheel.)
# torch is installed first, as scripts/setup.sh does (TORCH_SPEC), so that pip does not pull a
# multi-GB build for the open range; every other dependency is left to pip.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
venv=${NEWEST_VENV:-.venv-newest}
rm -rf "$venv" dist
"$PYTHON" -m venv "$venv"
log="$venv/setup.log"
{
  "$venv/bin/python" -m pip install --quiet --upgrade pip build
  # shellcheck disable=SC2086
  "$venv/bin/python" -m pip install --quiet ${TORCH_SPEC:-torch==2.13.0}
  "$venv/bin/python" -m pip install --quiet . pytest hypothesis scipy
} >"$log" 2>&1 || { cat "$log" >&2; echo "newest-versions set-up failed (log: $log)" >&2; exit 1; }
"$venv/bin/python" -m pip list 2>/dev/null | grep -iE "^(torch|torchrl|tensordict|gymnasium|minigrid|stable.baselines3|hydra-core|numpy) " \
  | sed 's/^/newest: /'
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
root=$PWD
converges() {  # ERPO from the installed package, outside the source tree (its package data)
  (cd "$work" && "$root/$venv/bin/erpo" train erpo/FrozenLake-L1-v0 --log-dir "runs-$1" --json \
    | "$root/$venv/bin/python" -c "import json, sys; r = json.load(sys.stdin); assert r['converged'], r; print('newest, $1: erpo train erpo/FrozenLake-L1-v0 converged after', r['frames_to_converge'], 'frames')")
}
converges "pip install ."
# the wheel (python -m build), installed over it
{
  "$venv/bin/python" -m build --wheel --outdir dist .
  "$venv/bin/python" -m pip install --quiet --force-reinstall --no-deps dist/erpo_torchrl-*.whl
} >>"$log" 2>&1 || { cat "$log" >&2; echo "building or installing the wheel failed (log: $log)" >&2; exit 1; }
converges "the wheel"
(
  cd "$work"
  "$root/$venv/bin/python" -c "import erpo_torchrl; assert 'site-packages' in erpo_torchrl.__file__"
  "$root/$venv/bin/erpo" train erpo/Taxi-L1-v0 --algo qlearning-b --total-frames 4096 --log-dir runs \
    --json > baseline.json
)
# the tests of every private name the project relies on, against the newest versions and the
# installed wheel (run outside the source tree, which would shadow it)
cp -r tests "$work/tests"
cd "$work"
"$root/$venv/bin/python" -m pytest -q -p no:cacheprovider -W "ignore::DeprecationWarning" \
  tests/test_compat.py tests/test_collectors.py tests/test_tabular_policy.py
