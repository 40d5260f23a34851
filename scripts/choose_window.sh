#!/usr/bin/env bash
# The window H of ours, chosen on training users only: users 0-16 of the default
# population train, 17-19 validate (the split of the shipped model and of scripts/sweep_ours.sh).
# Each run's validation rows are in runs/window/H.log; docs/RESULTS.md §8 reads them.
cd "$(dirname "$0")/.."
mkdir -p runs/window
for h in "$@"; do
  .venv/bin/fastadapt train --data data/default.npz --method ours --window "$h" --steps 5000 --val-users 17,18,19 --val-every 2500 --threads 1 \
    --out "runs/window/h$h" --log "runs/window/h$h.log" > "runs/window/h$h.out" 2>&1
done
.venv/bin/python -m research.window_choice runs/window docs/window_choice.json
