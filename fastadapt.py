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

    d = load_npz(a.data)
    r = report(d)
    print(markdown(r))
    if a.hidden_intent:
        from models.simulated import hidden_intent

        h = report(d, extra=hidden_intent(d))
        r["with_hidden_intent"] = h
        print(
            f"\nWith each row's hidden equilibrium-point offset as two more inputs (truth no method sees): "
            f"own-data gain {h['own_gain_mean']:.1%} ± {h['own_gain_sd']:.1%}, "
            f"fit on other users {h['pooled_mse']:.3e}, on own episodes {h['own_mse']:.3e}"
        )
    if a.json:
        Path(a.json).write_text(json.dumps(r, indent=2))


def _train(a):
    import torch

    from models.adaptation import AdaptConfig
    from models.data import load_npz
    from models.methods import METHODS, MethodConfig
    from models.training import train

    torch.set_num_threads(a.threads)
    if a.method not in METHODS:
        raise SystemExit(f"unknown method {a.method!r}; choose from {sorted(METHODS)}")
    d = load_npz(a.data)
    val = [int(u) for u in a.val_users.split(",")] if a.val_users else []
    unknown = sorted(set(val) - set(d.users.tolist()))
    if unknown:
        raise SystemExit(f"--val-users {unknown} are not in {a.data}")
    cfg = MethodConfig(
        k_users=a.k_users,
        n_support=a.n_support,
        n_query=a.n_query,
        outer_lr=a.outer_lr,
        adapt=AdaptConfig(steps=a.inner_steps, lr=a.inner_lr, decay=a.decay),
        lambda_init=a.lambda_init,
        lambda_bias=a.lambda_bias,
    )
    net_kwargs = {"hidden": a.hidden, "embedding_dim": a.embedding_dim}
    _, _, info, version = train(
        d,
        METHODS[a.method](cfg),
        a.steps,
        seed=a.seed,
        val_users=val,
        val_every=a.val_every,
        net_kwargs=net_kwargs,
        target=a.target,
        out=a.out,
        log_path=a.log,
        data_name=str(a.data),
    )
    t = info["training"]
    print(
        f"wrote {a.out}.safetensors/.json: model version {version}, {t['steps']} meta-updates "
        f"in {t['seconds']} s ({t['meta_updates_per_second']}/s)"
    )


def _serve(a):
    import uvicorn

    from service.app import create_app
    from service.settings import Settings

    overrides = {
        k: v
        for k, v in (
            ("host", a.host),
            ("port", a.port),
            ("database_url", a.database_url),
            ("checkpoint", a.checkpoint),
            ("access_log", a.access_log or None),
        )
        if v is not None
    }
    settings = Settings(**overrides)
    # One worker: the embedding cache lives in the process (see README, "Scaling out").
    uvicorn.run(
        create_app(settings),
        host=settings.host,
        port=settings.port,
        log_level=a.log_level,
        access_log=settings.access_log,
    )


def _openapi(a):
    from service.app import create_app
    from service.settings import Settings

    spec = json.dumps(create_app(Settings.model_construct()).openapi(), indent=2) + "\n"
    if a.out == "-":
        sys.stdout.write(spec)
    else:
        Path(a.out).write_text(spec)
        print(f"wrote {a.out}")


def _demo(a):
    from service.demo import run

    run(a.url, seed=a.seed, steps=a.steps)


def _evaluate(a):
    from dataclasses import replace

    from models.evaluation import PRESETS, evaluate
    from models.methods import TABLE_I

    proto = PRESETS[a.config]
    for k in ("folds", "steps", "seeds", "repeats", "jobs"):
        if getattr(a, k) is not None:
            proto = replace(proto, **{k: getattr(a, k)})
    methods = list(TABLE_I) if a.methods == "all" else a.methods.split(",")
    unknown = sorted(set(methods) - set(TABLE_I))
    if unknown:
        raise SystemExit(f"unknown methods {unknown}; choose from {list(TABLE_I)}")
    result = evaluate(a.data, a.out, methods, proto)
    print((Path(a.out) / "table.md").read_text())
    if a.analysis:
        from models.analysis import data_needs, embedding_analysis

        print(data_needs(a.data, a.out, proto))
        print(embedding_analysis(a.data, a.out, proto))
    return result


def _assess(a):
    import numpy as np
    import torch

    from models import checkpoint
    from models.data import load_npz
    from models.methods import make
    from models.protocol import evaluate_users
    from models.sampling import UserBatches

    torch.set_num_threads(a.threads)
    net, norm, adapt, doc = checkpoint.load(a.checkpoint)
    method = make(doc["method"])
    method.cfg.adapt = adapt
    d = load_npz(a.data)
    data = UserBatches(d, norm)
    method.prepare(data)
    r = evaluate_users(method, net, norm, data, d.users, np.random.default_rng(a.seed), repeats=a.repeats)
    print("| user | adapted | population (φ = 0) | zero-velocity | adapted vs population |")
    print("|---:|---:|---:|---:|---:|")
    for u in r["per_user"]:
        gain = 1 - u["adapted_mse"] / u["population_mse"]
        print(
            f"| {u['user']} | {u['adapted_mse']:.3e} | {u['population_mse']:.3e} | {u['zero_velocity_mse']:.3e} | "
            f"{gain:.1%} |"
        )
    gains = np.array([1 - u["adapted_mse"] / u["population_mse"] for u in r["per_user"]])
    sd = {
        k: np.std([u[k] for u in r["per_user"]], ddof=1) for k in ("adapted_mse", "population_mse", "zero_velocity_mse")
    }
    print(
        f"| mean ± sd | {r['adapted_mse']:.3e} ± {sd['adapted_mse']:.1e} | {r['population_mse']:.3e} ± "
        f"{sd['population_mse']:.1e} | {r['zero_velocity_mse']:.3e} ± {sd['zero_velocity_mse']:.1e} | "
        f"{gains.mean():.1%} ± {gains.std(ddof=1):.1%} |"
    )
    print(f"users better adapted than population: {int((gains > 0).sum())} of {len(gains)}")
    if a.record:
        summary = {k: r[k] for k in ("adapted_mse", "population_mse", "zero_velocity_mse")}
        checkpoint.update_info(
            a.checkpoint,
            evaluation={"data": a.data, "repeats": a.repeats, "seed": a.seed, "users": len(gains), **summary},
        )
        print(f"recorded in {a.checkpoint}.json")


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
    s.add_argument(
        "--hidden-intent",
        action="store_true",
        help="simulate the dataset again from its seed and also fit with the users' hidden intent",
    )
    s.set_defaults(run=_sim_report)

    s = sub.add_parser("train", help="meta-train a method and write a checkpoint")
    s.add_argument("--data", required=True)
    s.add_argument("--method", default="ours")
    s.add_argument("--steps", type=int, default=20000, help="meta-updates")
    s.add_argument("--out", required=True, help="checkpoint path without suffix: DIR/NAME")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--val-users", default="", help="comma-separated user ids held out for validation")
    s.add_argument("--val-every", type=int, default=2000)
    s.add_argument("--log", help="append validation rows (JSON lines) to this file")
    s.add_argument("--k-users", type=int, default=5)
    s.add_argument("--n-support", type=int, default=200)
    s.add_argument("--n-query", type=int, default=200)
    s.add_argument("--outer-lr", type=float, default=1e-3)
    s.add_argument("--inner-steps", type=int, default=5)
    s.add_argument("--inner-lr", type=float, default=0.05)
    s.add_argument("--decay", type=float, default=0.9)
    s.add_argument("--lambda-init", type=float, default=1.0)
    s.add_argument("--lambda-bias", type=float, default=0.1)
    s.add_argument("--hidden", type=int, default=128)
    s.add_argument("--embedding-dim", type=int, default=32)
    s.add_argument("--target", choices=["residual", "position"], default="residual")
    s.add_argument("--threads", type=int, default=2, help="torch threads")
    s.set_defaults(run=_train)

    s = sub.add_parser("serve", help="run the HTTP service (settings from FASTADAPT_* variables)")
    s.add_argument("--host")
    s.add_argument("--port", type=int)
    s.add_argument("--database-url")
    s.add_argument("--checkpoint")
    s.add_argument("--log-level", default="info")
    s.add_argument("--access-log", action="store_true", help="log every request (off by default: see README)")
    s.set_defaults(run=_serve)

    s = sub.add_parser("openapi", help="write the service's OpenAPI document")
    s.add_argument("--out", default="openapi.json")
    s.set_defaults(run=_openapi)

    s = sub.add_parser("demo", help="adapt an unseen simulated user on a running service and replay a trial")
    s.add_argument("--url", default="http://127.0.0.1:8000")
    s.add_argument("--seed", type=int, default=2026)
    s.add_argument("--steps", type=int, default=600, help="timesteps of the trial to replay")
    s.set_defaults(run=_demo)

    s = sub.add_parser("evaluate", help="cross-validated comparison of methods (the paper's Table I)")
    s.add_argument("--data", required=True)
    s.add_argument("--methods", default="all", help="'all' or comma-separated names")
    s.add_argument("--config", choices=["cpu", "paper", "test"], default="cpu", help="preset protocol")
    s.add_argument("--folds", type=int)
    s.add_argument("--steps", type=int, help="meta-updates per model")
    s.add_argument("--seeds", type=int)
    s.add_argument("--repeats", type=int, help="support/query draws per test user")
    s.add_argument("--jobs", type=int, help="cells trained in parallel (one torch thread each)")
    s.add_argument("--analysis", action="store_true", help="also the data-needs sweep and the embedding analysis")
    s.add_argument("--out", required=True)
    s.set_defaults(run=_evaluate)

    s = sub.add_parser("assess", help="adapted vs population vs zero-velocity MSE of a checkpoint on a dataset")
    s.add_argument("--checkpoint", required=True)
    s.add_argument("--data", required=True)
    s.add_argument("--repeats", type=int, default=5, help="support/query draws per user")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--threads", type=int, default=2)
    s.add_argument("--record", action="store_true", help="write the summary into the checkpoint's JSON")
    s.set_defaults(run=_assess)

    return p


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
