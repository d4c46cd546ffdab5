#!/usr/bin/env bash
# Sets up, then runs the main job: ERPO adapts the base policy of FrozenLake (optimal on level 0)
# to level 2 and prints the result, measured exactly against the level's optimum V*.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
exec .venv/bin/erpo train "${@:-erpo/FrozenLake-L2-v0}"
