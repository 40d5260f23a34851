"""The `fastadapt` console script: one subcommand per job."""

import argparse
import json
import sys
from pathlib import Path


class UsageError(Exception):
    """A bad argument or setting: main prints the message on one line and exits with 2."""


def _simulate(a):
    from tqdm import tqdm

    from research.data import save_npz
    from research.simulated import simulate_dataset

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
        from research.figures import plot_population

        for p in plot_population(d, a.plot):
            print(f"wrote {p}")


def _import_csv(a):
    from research.data import import_csv, save_npz

    d = import_csv(a.file)
    save_npz(d, a.out)
    print(f"wrote {a.out}: {len(d)} timesteps, {len(d.users)} users, dims {d.dims}")


def _sim_report(a):
    from research.data import load_npz
    from research.sim_report import hidden_intent_line, markdown, report

    d = load_npz(a.data)
    r = report(d)
    print(markdown(r))
    if a.hidden_intent:
        from research.simulated import hidden_intent

        r["with_hidden_intent"] = report(d, extra=hidden_intent(d))
        print("\n" + hidden_intent_line(r["with_hidden_intent"]))
    if a.json:
        Path(a.json).write_text(json.dumps(r, indent=2))


# `train` flags that override a method's settings (research.methods.config.OVERRIDES), with types.
SETTING_FLAGS = {
    "k_users": int,
    "n_support": int,
    "n_query": int,
    "outer_lr": float,
    "lambda_init": float,
    "lambda_bias": float,
    "target": str,
    "inner_steps": int,
    "decay": float,
    "inner_lr": float,
    "train_inner_lr": float,
    "embedding_dim": int,
    "state_width": int,
    "robot_width": int,
    "human_width": int,
    "hidden": int,
    "encoder_hidden": int,
    "history": int,
}


def _train(a):
    import torch

    from research.data import load_npz
    from research.methods import config_for, make
    from research.training import train

    torch.set_num_threads(a.threads)
    overrides = {k: getattr(a, k) for k in SETTING_FLAGS if getattr(a, k) is not None}
    try:
        cfg = config_for(a.method, **overrides)
        method = make(a.method, cfg)
    except ValueError as e:
        raise UsageError(str(e)) from None
    d = load_npz(a.data)
    if a.users:
        users = [int(u) for u in a.users.split(",")]
        missing = sorted(set(users) - set(d.users.tolist()))
        if missing:
            raise UsageError(f"--users {missing} are not in {a.data}")
        d = d.of_users(users)
    val = [int(u) for u in a.val_users.split(",")] if a.val_users else []
    unknown = sorted(set(val) - set(d.users.tolist()))
    if unknown:
        raise UsageError(f"--val-users {unknown} are not in {a.data}")
    _, _, info, version = train(
        d,
        method,
        a.steps,
        seed=a.seed,
        val_users=val,
        val_every=a.val_every,
        out=a.out,
        log_path=a.log,
        data_name=str(a.data),
        device=a.device,
    )
    t = info["training"]
    print(
        f"wrote {a.out}.safetensors/.json: model version {version}, {t['steps']} meta-updates "
        f"in {t['seconds']} s ({t['meta_updates_per_second']}/s)"
    )


def _serve(a):
    import os

    import uvicorn

    from service.app import create_app

    overrides = {
        k: v
        for k, v in (
            ("host", a.host),
            ("port", a.port),
            ("database_url", a.database_url),
            ("checkpoint", a.checkpoint),
            ("access_log", a.access_log or None),
            ("plane", a.plane),
        )
        if v is not None
    }
    settings = settings_or_exit(overrides)
    preflight(settings)
    # On SIGTERM uvicorn stops accepting, lets requests in flight finish (an /adapt is one
    # transaction: stored whole or not at all) for up to shutdown_timeout_s, then exits.
    run = {
        "host": settings.host,
        "port": settings.port,
        "log_level": a.log_level,
        "access_log": settings.access_log,
        "timeout_graceful_shutdown": settings.shutdown_timeout_s,
        "ws_max_size": 1 << 20,  # /predict/stream: larger messages close the stream (1009)
    }
    if a.workers == 1:
        uvicorn.run(create_app(settings), **run)
        return
    # Several processes on one port: each builds its app from the same FASTADAPT_* settings and keeps
    # its cache in step with the others through the store's change feed; their metrics meet in
    # prometheus-client's multiprocess directory.
    import tempfile

    from service import workers

    os.environ.update({f"FASTADAPT_{k.upper()}": str(v) for k, v in overrides.items()})
    os.environ.setdefault("PROMETHEUS_MULTIPROC_DIR", tempfile.mkdtemp(prefix="fastadapt-metrics-"))
    os.environ[workers.SUPERVISOR] = str(os.getpid())  # the workers end with this process, however it ends
    uvicorn.run("service.app:create_app", factory=True, workers=a.workers, **run)


def settings_or_exit(overrides: dict):
    """Validated settings, or a UsageError naming each bad setting by its variable."""
    from pydantic import ValidationError

    from service.settings import Settings

    try:
        return Settings(**overrides)
    except ValidationError as e:
        name = lambda err: "FASTADAPT_" + ("_".join(str(p) for p in err["loc"]).upper() or "SETTINGS")  # noqa: E731
        bad = [f"{name(err)}: {err['msg']}" for err in e.errors()]
        raise UsageError("; ".join(bad)) from None


def preflight(settings) -> None:
    """Fail before the server starts, with one line, on a checkpoint or database it cannot use."""
    from sqlalchemy import text
    from sqlalchemy.exc import SQLAlchemyError

    from models.api import Model
    from service.db import make_engine
    from service.migrate import upgrade_to_head

    Model(settings.checkpoint)  # a CheckpointError names the file
    engine = make_engine(settings.database_url)
    try:
        with engine.connect() as conn:
            conn.execute(text("SELECT 1"))
        upgrade_to_head(engine)
    except SQLAlchemyError as e:
        reason = str(e.orig if getattr(e, "orig", None) is not None else e).splitlines()[0][:200]
        raise UsageError(f"FASTADAPT_DATABASE_URL: cannot open the database ({type(e).__name__}: {reason})") from None
    finally:
        engine.dispose()


def _store_sessions(a):
    """Write sessions on the store named by the settings (migrated to this code's schema)."""
    from service.db import make_engine, session_factory
    from service.migrate import upgrade_to_head

    overrides = {"database_url": a.database_url} if a.database_url else {}
    settings = settings_or_exit(overrides)
    engine = make_engine(settings.database_url)
    upgrade_to_head(engine)
    return session_factory(engine, write=True)


def _actor() -> str:
    import getpass

    return f"cli:{getpass.getuser()}"


def _keys(a):
    from service import store

    sessions = _store_sessions(a)
    with sessions() as session:
        if a.keys_command == "create":
            try:
                key = store.create_key(session, a.name, a.role, _actor())
            except ValueError as e:
                raise UsageError(str(e)) from None
            print(key)
            print(f"made key {a.name!r} (role {a.role}); it is shown once: store it now", file=sys.stderr)
        elif a.keys_command == "list":
            print("| name | role | created | revoked |\n|---|---|---|---|")
            for k in store.list_keys(session):
                revoked = k.revoked_at.isoformat(timespec="seconds") if k.revoked_at else ""
                print(f"| {k.name} | {k.role} | {k.created_at.isoformat(timespec='seconds')} | {revoked} |")
        elif not store.revoke_key(session, a.name, _actor()):
            raise UsageError(f"no active key named {a.name!r}")
        else:
            print(f"revoked key {a.name!r}")


def _readapt(a):
    import torch

    from models.api import Model
    from service.access import Caller
    from service.readapt import ProgressBar, readapt_all

    overrides = {k: v for k, v in (("database_url", a.database_url), ("checkpoint", a.checkpoint)) if v}
    settings = settings_or_exit(overrides)
    torch.set_num_threads(a.threads)
    model = Model(settings.checkpoint)
    sessions = _store_sessions(a)
    print(f"re-adapting everyone whose newest embedding is not of model {model.version}", file=sys.stderr)
    r = readapt_all(sessions, model, Caller(_actor(), "operator"), settings.keep_versions, ProgressBar("readapt"))
    print(f"re-adapted {len(r.done)} people to model {model.version}")
    for user, why in sorted(r.failed.items()):
        print(f"could not re-adapt {user}: {why}")
    if r.changed:
        print(f"{len(r.changed)} people changed while this ran ({', '.join(r.changed[:10])}…): run it again")
    return 1 if r.failed else 0


def _openapi(a):
    from service.app import create_app
    from service.settings import Settings

    spec = json.dumps(create_app(Settings.model_construct()).openapi(), indent=2) + "\n"
    if a.out == "-":
        sys.stdout.write(spec)
    else:
        Path(a.out).write_text(spec)
        print(f"wrote {a.out}")


def _asyncapi(a):
    from service.asyncapi import asyncapi
    from service.inputs import InputContract
    from service.settings import Settings

    settings = Settings.model_construct()
    spec = json.dumps(asyncapi(InputContract.of_checkpoint(settings.checkpoint, settings)), indent=2) + "\n"
    Path(a.out).write_text(spec)
    print(f"wrote {a.out}")


def _demo(a):
    from clients.demo import api_key, run

    run(a.url, api_key(a.key, a.key_file), seed=a.seed, steps=a.steps)


def _evaluate(a):
    from dataclasses import replace

    from research.evaluation import PRESETS, evaluate
    from research.methods import TABLE_I

    proto = PRESETS[a.config]
    for k in ("folds", "steps", "seeds", "repeats", "jobs", "device"):
        if getattr(a, k) is not None:
            proto = replace(proto, **{k: getattr(a, k)})
    methods = list(TABLE_I) if a.methods == "all" else a.methods.split(",")
    unknown = sorted(set(methods) - set(TABLE_I))
    if unknown:
        raise UsageError(f"unknown methods {unknown}; choose from {list(TABLE_I)}")
    result = evaluate(a.data, a.out, methods, proto)
    print((Path(a.out) / "table.md").read_text())
    if a.analysis:
        from research.analysis import data_needs, embedding_analysis

        print(data_needs(a.data, a.out, proto))
        print(embedding_analysis(a.data, a.out, proto))
    return result


def _curves(a):
    from research import curves

    methods = list(curves.METHODS) if a.methods == "all" else a.methods.split(",")
    unknown = sorted(set(methods) - set(curves.METHODS) - set(curves.EXTRA))
    if unknown:
        raise UsageError(f"unknown methods {unknown}; choose from {[*curves.METHODS, *curves.EXTRA]}")
    budgets = tuple(int(b) for b in a.budgets.split(","))
    users = [int(u) for u in a.train_users.split(",")] if a.train_users else list(range(17))
    result = curves.learning_curves(a.data, a.eval_data, a.out, methods, budgets, users, a.repeats, a.seed, a.jobs)
    print(curves.markdown(result))
    curves.plot(result, Path(a.out) / "learning_curves.png")


def _results(a):
    from research.results import regenerate

    changed = regenerate(write=not a.check)
    if a.check and changed:
        print(f"docs/RESULTS.md differs from the committed run outputs in: {', '.join(changed)}", file=sys.stderr)
        return 1
    print(f"regenerated {', '.join(changed)}" if changed else "docs/RESULTS.md matches the committed run outputs")
    return 0


def _assess(a):
    import torch

    from models import checkpoint
    from research.assess import assess, markdown, summary

    torch.set_num_threads(a.threads)
    r = assess(a.checkpoint, a.data, repeats=a.repeats, seed=a.seed)
    print(markdown(r))
    if a.record:
        checkpoint.update_info(a.checkpoint, evaluation=summary(r, a.data, a.repeats, a.seed))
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
    s.add_argument("--method", default="ours", help="a row of Table I (research/methods)")
    s.add_argument("--steps", type=int, default=20000, help="meta-updates")
    s.add_argument("--out", required=True, help="checkpoint path without suffix: DIR/NAME")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--users", default="", help="comma-separated user ids to use (default: all of --data)")
    s.add_argument("--val-users", default="", help="comma-separated user ids held out for validation")
    s.add_argument("--val-every", type=int, default=2000)
    s.add_argument("--log", help="append validation rows (JSON lines) to this file")
    for name, kind in SETTING_FLAGS.items():
        flag = "--" + name.replace("_", "-")
        s.add_argument(flag, type=kind, help="override the method's setting (research/methods/config.py)")
    s.add_argument("--threads", type=int, default=2, help="torch threads")
    s.add_argument("--device", default="cpu", help="torch device: cpu or cuda (where a GPU is lent)")
    s.set_defaults(run=_train)

    s = sub.add_parser("serve", help="run the HTTP service (settings from FASTADAPT_* variables)")
    s.add_argument("--host")
    s.add_argument("--port", type=int)
    s.add_argument("--database-url")
    s.add_argument("--checkpoint")
    s.add_argument("--log-level", default="info")
    s.add_argument("--access-log", action="store_true", help="log every request (off by default: see README)")
    s.add_argument("--workers", type=int, default=1, help="server processes on the port (they share the store)")
    s.add_argument(
        "--plane",
        choices=["all", "predict", "control"],
        help="the routes served: the robots' (predict), registration and dashboards' (control), or all (default)",
    )
    s.set_defaults(run=_serve)

    s = sub.add_parser("openapi", help="write the service's OpenAPI document")
    s.add_argument("--out", default="openapi.json")
    s.set_defaults(run=_openapi)

    s = sub.add_parser("asyncapi", help="write the streaming route's AsyncAPI document")
    s.add_argument("--out", default="asyncapi.json")
    s.set_defaults(run=_asyncapi)

    s = sub.add_parser("demo", help="adapt an unseen simulated user on a running service and replay a trial")
    s.add_argument("--url", default="http://127.0.0.1:8000")
    s.add_argument("--seed", type=int, default=2026)
    s.add_argument("--steps", type=int, default=600, help="timesteps of the trial to replay")
    s.add_argument("--key", help="an operator key (default: $FASTADAPT_API_KEY, else the key file)")
    s.add_argument("--key-file", default="fastadapt.keys.json", help="the key file a first start wrote")
    s.set_defaults(run=_demo)

    s = sub.add_parser("readapt", help="re-adapt every stored person to a checkpoint (resumable, runs beside servers)")
    s.add_argument("--checkpoint", required=True, help="the new checkpoint stem")
    s.add_argument("--database-url")
    s.add_argument("--threads", type=int, default=1, help="torch threads")
    s.set_defaults(run=_readapt)

    s = sub.add_parser("keys", help="API keys: create, list, revoke (on the store of FASTADAPT_DATABASE_URL)")
    s.add_argument("--database-url")
    ks = s.add_subparsers(dest="keys_command", required=True)
    k = ks.add_parser("create", help="make a key and print it once")
    k.add_argument("--role", required=True, choices=["robot", "dashboard", "operator"])
    k.add_argument("--name", required=True)
    ks.add_parser("list", help="names, roles and dates (never the keys)")
    k = ks.add_parser("revoke", help="revoke a key by name (every server stops accepting it)")
    k.add_argument("name")
    s.set_defaults(run=_keys)

    s = sub.add_parser("evaluate", help="cross-validated comparison of methods (the paper's Table I)")
    s.add_argument("--data", required=True)
    s.add_argument("--methods", default="all", help="'all' or comma-separated names")
    s.add_argument("--config", choices=["cpu", "paper", "test"], default="cpu", help="preset protocol")
    s.add_argument("--folds", type=int)
    s.add_argument("--steps", type=int, help="meta-updates per model")
    s.add_argument("--seeds", type=int)
    s.add_argument("--repeats", type=int, help="support/query draws per test user")
    s.add_argument("--jobs", type=int, help="cells trained in parallel (one torch thread each)")
    s.add_argument("--device", help="torch device for training and evaluation: cpu (default) or cuda")
    s.add_argument("--analysis", action="store_true", help="also the data-needs sweep and the embedding analysis")
    s.add_argument("--out", required=True)
    s.set_defaults(run=_evaluate)

    s = sub.add_parser("curves", help="learning curves: MSE on unseen people against meta-updates (resumable)")
    s.add_argument("--data", required=True, help="the training population")
    s.add_argument("--eval-data", required=True, help="the people to evaluate on (another population)")
    s.add_argument("--methods", default="all", help="'all' (the issue's seven and fine-tuning) or comma-separated")
    s.add_argument("--budgets", default="1000,2000,5000,10000,20000", help="meta-updates at which to evaluate")
    s.add_argument("--train-users", default="", help="comma-separated ids (default 0-16)")
    s.add_argument("--repeats", type=int, default=5, help="support/query draws per person")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--jobs", type=int, default=2, help="training runs in parallel (one torch thread each)")
    s.add_argument("--out", required=True)
    s.set_defaults(run=_curves)

    s = sub.add_parser("results", help="regenerate docs/RESULTS.md's tables and figures from the committed outputs")
    s.add_argument("--check", action="store_true", help="only report blocks that differ (exit 1), write nothing")
    s.set_defaults(run=_results)

    s = sub.add_parser("assess", help="adapted vs population vs zero-velocity MSE of a checkpoint on a dataset")
    s.add_argument("--checkpoint", required=True)
    s.add_argument("--data", required=True)
    s.add_argument("--repeats", type=int, default=5, help="support/query draws per user")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--threads", type=int, default=2)
    s.add_argument("--record", action="store_true", help="write the summary into the checkpoint's JSON")
    s.set_defaults(run=_assess)

    return p


RESEARCH_MODULES = {"research", "airhockey", "matplotlib", "sklearn", "tqdm"}


def main(argv=None) -> int:
    from models.contract import ContractError

    args = build_parser().parse_args(argv)
    try:
        code = args.run(args)
    except (ContractError, OSError, UsageError) as e:  # bad data, checkpoint, path or setting: one line
        print(f"error: {e}", file=sys.stderr)
        return 2
    except ModuleNotFoundError as e:
        if (e.name or "").split(".")[0] not in RESEARCH_MODULES:
            raise
        print(f"error: `fastadapt {args.command}` needs the research extra: pip install '.[research]'", file=sys.stderr)
        return 2
    return code if isinstance(code, int) else 0


if __name__ == "__main__":
    sys.exit(main())
