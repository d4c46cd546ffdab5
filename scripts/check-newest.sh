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
  "$venv/bin/python" -m build --wheel --outdir dist .
  "$venv/bin/python" -m pip install --quiet dist/erpo_torchrl-*.whl pytest hypothesis scipy
} >"$log" 2>&1 || { cat "$log" >&2; echo "newest-versions set-up failed (log: $log)" >&2; exit 1; }
"$venv/bin/python" -m pip list 2>/dev/null | grep -iE "^(torch|torchrl|tensordict|gymnasium|minigrid|stable.baselines3|hydra-core|numpy) " \
  | sed 's/^/newest: /'
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
root=$PWD
# from outside the source tree: the installed wheel, with its layouts and hyperparameter files
(
  cd "$work"
  "$root/$venv/bin/erpo" train erpo/FrozenLake-L1-v0 --log-dir runs --json > train.json
  "$root/$venv/bin/python" - <<'EOF'
import json
result = json.load(open("train.json"))
assert result["converged"], result
print(f"newest: erpo train erpo/FrozenLake-L1-v0 converged after {result['frames_to_converge']} frames "
      f"(greedy {result['greedy_return']:.4f}, V* {result['optimal_return']:.4f})")
import erpo_torchrl
assert "site-packages" in erpo_torchrl.__file__, erpo_torchrl.__file__
EOF
  "$root/$venv/bin/erpo" train erpo/Taxi-L1-v0 --algo qlearning-b --total-frames 4096 --log-dir runs \
    --json > baseline.json
)
# the tests of every private name the project relies on, against the newest versions and the
# installed wheel (run outside the source tree, which would shadow it)
cp -r tests "$work/tests"
cd "$work"
"$root/$venv/bin/python" -m pytest -q -p no:cacheprovider -W "ignore::DeprecationWarning" \
  tests/test_compat.py tests/test_collectors.py tests/test_tabular_policy.py
