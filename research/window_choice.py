"""The choice of the window H on training users (scripts/choose_window.sh): each H's
validation rows, collected into docs/window_choice.json, and their table."""

import json
import sys
from pathlib import Path


def collect(log_dir: Path) -> dict:
    runs = {}
    for log in sorted(log_dir.glob("h*.log"), key=lambda p: int(p.stem[1:])):
        rows = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
        runs[log.stem[1:]] = [
            {k: r[k] for k in ("step", "seconds", "val_adapted_mse", "val_population_mse", "val_zero_velocity_mse")}
            for r in rows
        ]
    return {"train_users": "0-16 of data/default.npz", "val_users": [17, 18, 19], "runs": runs}


def markdown(c: dict) -> str:
    steps = sorted({r["step"] for rows in c["runs"].values() for r in rows})
    head = " | ".join(f"adapted, {s:,} updates" for s in steps)
    lines = [
        f"| H | {head} | φ = 0, {steps[-1]:,} updates | gain of adapting |",
        "|---:|" + "---:|" * (len(steps) + 2),
    ]
    for h, rows in c["runs"].items():
        by = {r["step"]: r for r in rows}
        last = by.get(steps[-1])
        cells = [f"{by[s]['val_adapted_mse']:.3e}" if s in by else "–" for s in steps]
        pop = f"{last['val_population_mse']:.3e}" if last else "–"
        gain = f"{1 - last['val_adapted_mse'] / last['val_population_mse']:.1%}" if last else "–"
        lines.append(f"| {h} | " + " | ".join(cells) + f" | {pop} | {gain} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    out = Path(sys.argv[2])
    out.write_text(json.dumps(collect(Path(sys.argv[1])), indent=2))
    print(f"wrote {out}")
