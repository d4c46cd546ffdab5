#!/usr/bin/env bash
# Start-up of the entry points, each measured three times in one run (best of three, seconds),
# beside importing TorchRL's own trainer configs (the floor of every Hydra entry, whose configs
# subclass TorchRL's). Run it on an idle machine: the numbers are wall-clock seconds.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=.venv/bin/python
best_of_three() {  # label, command...
    local label=$1 best=
    shift
    for _ in 1 2 3; do
        local start end
        start=$(date +%s.%N)
        "$@" >/dev/null 2>&1 || true  # an error's first line is part of what is timed
        end=$(date +%s.%N)
        best=$(echo "$start $end ${best:-1e9}" | awk '{d=$2-$1; print (d<$3)?d:$3}')
    done
    printf '%-52s %6.2f s\n' "$label" "$best"
}
best_of_three "erpo --help" .venv/bin/erpo --help
best_of_three "erpo train no/SuchEnv-v0 (the error)" .venv/bin/erpo train no/SuchEnv-v0
best_of_three "erpo solve (torch, no TorchRL)" .venv/bin/erpo solve erpo/FrozenLake-L1-v0 --out "$(mktemp -d)/pi.npy"
best_of_three "import torchrl.trainers.algorithms.configs" $PY -c "import torchrl.trainers.algorithms.configs"
best_of_three "python trainers/erpo/train.py --help" $PY trainers/erpo/train.py --help
best_of_three "python trainers/ppo/train.py --help" $PY trainers/ppo/train.py --help
