#!/usr/bin/env bash
# Hyper-parameter choice on training users only: users 17-19 of the default population validate.
cd "$(dirname "$0")/.."
run() { name=$1; shift; .venv/bin/fastadapt train --data data/default.npz --steps 6000 --val-users 17,18,19 \
  --val-every 6000 --threads 1 --out runs/sweep/$name --log runs/sweep/$name.log "$@" > runs/sweep/$name.out 2>&1; }
run base & run lam1_0.1 --lambda-init 0.1 & wait
run lam2_1 --lambda-bias 1.0 & run lam2_0.01 --lambda-bias 0.01 & wait
run decay_0.7 --decay 0.7 & run decay_1.0 --decay 1.0 & wait
run position --target position & run hidden_256 --hidden 256 & wait
