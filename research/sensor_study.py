"""The sensor study (scripts/sensor_study.sh): Table I rows on the default population recorded
through a device's sensors, and how the window's advantage over ours changes with the position
noise. `python -m research.sensor_study runs docs/sensors.json` collects the runs' cells."""

import json
import sys
from pathlib import Path

import numpy as np

from airhockey import Sensors

# Run folder → (sensors, position noise in encoder counts); the exact one is the window table's.
LEVELS = {
    "table1_window": ("exact", None),
    "device_noise0": ("device", 0),
    "device": ("device", 1),
    "device_noise4": ("device", 4),
}


def _mse(cells: Path, method: str, fold: int) -> float | None:
    p = cells / f"{method}_f{fold}_s0.json"
    return json.loads(p.read_text())["mse"] if p.exists() else None


def measurement_error(exact: Path, measured: Path) -> dict:
    """How far the recorded handle position (m) and the paddle's velocity on the table (m/s) are
    from the exact ones: SD over all rows and axes, and the velocity's own SD."""
    from research.data import load_npz

    a, b = load_npz(exact), load_npz(measured)
    return {
        "position_error_sd": float(np.std(b.human - a.human)),
        "velocity_error_sd": float(np.std(b.state[:, 2:4] - a.state[:, 2:4])),
        "velocity_sd": float(np.std(a.state[:, 2:4])),
    }


def collect(runs: Path, folds: int = 5, data: Path = Path("data"), kept: dict | None = None) -> dict:
    """The study from the runs' cells; a level or table whose runs are not here is taken from `kept`
    (the study as last collected), so a machine can add one level without rerunning the others."""
    kept = kept or {"sweep": []}
    sweep = []
    for name, (sensors, counts) in LEVELS.items():
        cells = runs / name / "cells"
        rows = [tuple(_mse(cells, m, f) for m in ("ours", "ours_window", "noise_floor")) for f in range(folds)]
        rows = [r for r in rows if None not in r]
        if not rows:
            sweep += [r for r in kept["sweep"] if (r["sensors"], r["noise_counts"]) == (sensors, counts)]
            continue
        ours, hist, floor = np.array(rows).T
        ratio, excess = hist / ours, (hist - floor) / (ours - floor)
        sweep.append(
            {
                "sensors": sensors,
                "noise_counts": counts,
                "folds": len(rows),
                "ours": float(ours.mean()),
                "ours_window": float(hist.mean()),
                "noise_floor": float(floor.mean()),
                "ratio": float(ratio.mean()),
                "ratio_sd": float(ratio.std(ddof=1)) if len(ratio) > 1 else 0.0,
                "excess_ratio": float(excess.mean()),
                "excess_ratio_sd": float(excess.std(ddof=1)) if len(excess) > 1 else 0.0,
            }
        )
    if (runs / "device" / "results.json").exists():
        device = json.loads((runs / "device" / "results.json").read_text())
        error = measurement_error(data / "default.npz", data / "device.npz")
    else:
        device, error = kept["device"], kept["measurement_error"]
    return {"sensors": Sensors().to_dict(), "measurement_error": error, "device": device, "sweep": sweep}


def markdown(doc: dict) -> str:
    from research.evaluation import markdown as table

    q, e = doc["sensors"]["resolution"], doc["measurement_error"]
    lines = [
        f"The recorded handle position is off by {e['position_error_sd'] * 1e3:.3f} mm (SD) and the paddle's "
        f"velocity by {e['velocity_error_sd']:.3f} m/s on the table ({e['velocity_error_sd'] / e['velocity_sd']:.0%} "
        "of its SD).",
        "",
        table(doc["device"]),
        "How the window's advantage changes with the position noise: ours with the window ÷ ours, per fold "
        "(mean ± sd), of the MSE and of the MSE above the noise floor (the motor noise and the measurement's "
        "own noise in the target, which no model can predict):",
        "",
        "| positions | noise SD | folds | ours | ours + window | noise floor | ratio | ratio above the floor |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in doc["sweep"]:
        if r["sensors"] == "exact":
            what, noise = "exact (the simulator's)", "–"
        else:
            n = r["noise_counts"]
            what, noise = "device sensors", f"{n} count{'' if n == 1 else 's'} ({n * q * 1e3:.3f} mm)" if n else "none"
        lines.append(
            f"| {what} | {noise} | {r['folds']} | {r['ours']:.3e} | {r['ours_window']:.3e} | {r['noise_floor']:.3e} | "
            f"{r['ratio']:.3f} ± {r['ratio_sd']:.3f} | {r['excess_ratio']:.3f} ± {r['excess_ratio_sd']:.3f} |"
        )
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    out = Path(sys.argv[2])
    kept = json.loads(out.read_text()) if out.exists() else None
    out.write_text(json.dumps(collect(Path(sys.argv[1]), kept=kept), indent=2) + "\n")
    print(f"wrote {out}")
