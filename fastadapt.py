"""The `fastadapt` console script: one subcommand per job."""

import argparse
import json
import sys
from pathlib import Path


def _simulate(a):
    from tqdm import tqdm

    from models.data import save_npz
    from models.simulated import simulate_dataset

    d = simulate_dataset(
        a.users,
        seed=a.seed,
        trials=(a.trials_min, a.trials_max),
        progress=lambda it: tqdm(it, desc="simulate", unit="step"),
    )
    save_npz(d, a.out)
    trials = len(set(zip(d.user, d.episode, strict=True)))
    print(f"wrote {a.out}: {len(d)} timesteps, {len(d.users)} users, {trials} trials")
    if a.plot:
        from models.figures import plot_population

        for p in plot_population(d, a.plot):
            print(f"wrote {p}")


def _import_csv(a):
    from models.data import import_csv, save_npz

    d = import_csv(a.file)
    save_npz(d, a.out)
    print(f"wrote {a.out}: {len(d)} timesteps, {len(d.users)} users, dims {d.dims}")


def _sim_report(a):
    from models.data import load_npz
    from models.sim_report import markdown, report

    r = report(load_npz(a.data))
    print(markdown(r))
    if a.json:
        Path(a.json).write_text(json.dumps(r, indent=2))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="fastadapt", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("simulate", help="generate a simulated population as .npz")
    s.add_argument("--users", type=int, default=20)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--trials-min", type=int, default=80)
    s.add_argument("--trials-max", type=int, default=88)
    s.add_argument("--out", required=True)
    s.add_argument("--plot", metavar="DIR", help="also render an episode and users' trajectories as PNG")
    s.set_defaults(run=_simulate)

    s = sub.add_parser("import-csv", help="convert recorded logs (CSV) to the dataset format")
    s.add_argument("file")
    s.add_argument("--out", required=True)
    s.set_defaults(run=_import_csv)

    s = sub.add_parser("sim-report", help="predictability and individual differences of a dataset")
    s.add_argument("--data", required=True)
    s.add_argument("--json", help="also write the numbers as JSON")
    s.set_defaults(run=_sim_report)

    for register in _EXTRA:
        register(sub)
    return p


_EXTRA = []  # later parts add their subcommands here


def main(argv=None) -> int:
    from models.data import DataError

    args = build_parser().parse_args(argv)
    try:
        args.run(args)
    except DataError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
