#!/usr/bin/env bash
# The history window H of ours, chosen on training users only: users 0-16 of the default
# population train, 17-19 validate (the split of the shipped model and of scripts/sweep_ours.sh).
# Each run's validation rows are in runs/history/H.log; docs/RESULTS.md §8 reads them.
cd "$(dirname "$0")/.."
mkdir -p runs/history
for h in "$@"; do
  .venv/bin/fastadapt train --data data/default.npz --method ours --history "$h" --steps 5000 --val-users 17,18,19 --val-every 2500 --threads 1 \
    --out "runs/history/h$h" --log "runs/history/h$h.log" > "runs/history/h$h.out" 2>&1
done
.venv/bin/python -m research.history_choice runs/history docs/history_choice.json
