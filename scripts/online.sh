#!/usr/bin/env bash
# docs/RESULTS.md §14: online adaptation and regions, from the data of §1 (and its device and
# calibration populations). Each step writes its JSON under docs/online/; rerun a step alone to redo it.
set -euo pipefail
F=.venv/bin/fastadapt
[ -f data/calibration.npz ] || $F simulate --users 20 --seed 5 --out data/calibration.npz
[ -f data/default.npz ] || $F simulate --users 20 --seed 0 --out data/default.npz
[ -f data/unseen.npz ] || $F simulate --users 20 --seed 1 --out data/unseen.npz
[ -f data/unseen_device.npz ] || $F simulate --users 20 --seed 1 --sensors device --out data/unseen_device.npz
for m in window default; do $F calibrate --checkpoint models/checkpoints/$m --data data/calibration.npz --record; done
$F online --data data/default.npz --seeds 0 --choose --out docs/online/choice.json
$F online --data data/unseen.npz --out docs/online/unseen_exact.json
$F online --data data/unseen_device.npz --out docs/online/unseen_device.json
$F online --drift --out docs/online/drift.json
