#!/bin/sh
# The sensor study of docs/RESULTS.md ("Sensors like a real handle's"): the default population
# recorded through a device's sensors, and the window's rows on it; then the same population at
# other position-noise levels (in encoder counts; NOISE_LEVELS="0 4" adds the sensors without noise)
# for ours with and without the window. The exact level is the window table's run
# (runs/table1_window). Collected into docs/sensors.json (research/sensor_study.py), which keeps the
# levels and tables collected before whose runs are not on this machine.
set -e
JOBS=${JOBS:-1}
fastadapt simulate --users 20 --seed 0 --sensors device --out data/device.npz
fastadapt evaluate --data data/device.npz --config cpu --jobs "$JOBS" --out runs/device \
  --methods ours,ours_window,supervised_fixed,supervised_finetuned,supervised_fixed_window,supervised_finetuned_window,zero_velocity,noise_floor
for n in ${NOISE_LEVELS:-4}; do
  fastadapt simulate --users 20 --seed 0 --sensors device --sensor-noise "$n" --out "data/device_noise$n.npz"
  fastadapt evaluate --data "data/device_noise$n.npz" --config cpu --jobs "$JOBS" --out "runs/device_noise$n" \
    --methods ours,ours_window,noise_floor
done
python -m research.sensor_study runs docs/sensors.json
