#!/usr/bin/env bash
# Sets up (with the ray extra: the Ray tests run, not skip), then runs the test suite on every
# core with pytest-xdist (PYTEST_WORKERS, default auto: one worker per core; 0 runs it in this
# process). --dist loadgroup keeps the tests of an xdist_group on one worker (tests/conftest.py:
# a shared module fixture, the Ray cluster). pyproject.toml's addopts add --durations=20.
#
# Two tiers: by default every test but the system tier (pytest.mark.system: the Ray cluster,
# killed workers, signals, the docs page and the example run whole); --system runs that tier
# only, --all both at once. .ci/run runs the default, then --system. Other arguments go to pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
TIER=(-m "not system")
case "${1:-}" in
  --system) TIER=(-m system); shift ;;
  --all) TIER=(); shift ;;
esac
# one torch (OpenMP) thread per process: a worker per core, and the processes the tests start
# inherit it (tests/conftest.py sets the same where pytest is run by hand)
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
EXTRAS=${EXTRAS:-dev,ray} scripts/setup.sh
exec .venv/bin/python -m pytest -q -n "${PYTEST_WORKERS:-auto}" --dist loadgroup "${TIER[@]}" "$@"
