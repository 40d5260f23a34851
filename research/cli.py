"""The research subcommands: datasets (simulate, import-csv, sim-report), training and assessment
(train, assess), the comparison of methods (evaluate, curves, results) and the demo. Each parser
sits beside its handler; the handlers import the research code when they run."""

import json
import sys
from pathlib import Path


class UsageError(SystemExit):
    """A bad argument: the command ends with this one line (exit status 2 under `fastadapt`)."""

    def __init__(self, message: str):
        super().__init__(f"error: {message}")


def add_commands(sub) -> None:
    adders = (_add_simulate, _add_import_csv, _add_sim_report, _add_train, _add_assess, _add_evaluate, _add_export)
    for add in (
        *adders,
        _add_curves,
        _add_results,
        _add_drift,
        _add_calibrate,
        _add_online,
        _add_horizon,
        _add_plan_forecaster,
        _add_demo,
    ):
        add(sub)


# `train` flags that override a method's settings (research.methods.config.OVERRIDES), with types.
SETTING_FLAGS = {
    "k_users": int,
    "n_support": int,
    "n_query": int,
    "outer_lr": float,
    "lambda_init": float,
    "lambda_bias": float,
    "target": str,
    "window_dropout": float,
    "reptile_start": float,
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
    "window": int,
}


def _add_simulate(sub) -> None:
    s = sub.add_parser("simulate", help="generate a simulated population as .npz")
    s.add_argument("--users", type=int, default=20)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--trials-min", type=int, default=80)
    s.add_argument("--trials-max", type=int, default=88)
    s.add_argument("--out", required=True)
    s.add_argument("--plot", metavar="DIR", help="also render an episode and users' trajectories as PNG")
    s.add_argument(
        "--sensors",
        choices=["exact", "device"],
        default="exact",
        help="record exact positions, or as a real handle's sensors would (docs/SIMULATOR.md, 'Sensors')",
    )
    s.add_argument("--sensor-noise", type=float, help="with --sensors device: position noise SD in encoder counts")
    s.add_argument("--sensor-latency", type=int, default=0, help="with --sensors device: rows the handle lags (0 or 1)")
    s.add_argument(
        "--plans",
        choices=["none", "segments", "pairs"],
        default="none",
        help="planned segments in every trial, or counterfactual pairs (trials then counts pairs); docs/SIMULATOR.md",
    )
    s.add_argument("--horizon", type=int, default=50, help="with --plans: steps of a planned segment")
    s.set_defaults(run=_simulate)


def _simulate(a):
    from tqdm import tqdm

    from research.data import save_npz
    from research.simulated import simulate_dataset

    sensors = None
    if a.sensors == "device":
        from airhockey import Sensors

        counts = {} if a.sensor_noise is None else {"noise": a.sensor_noise * Sensors().resolution}
        try:
            sensors = Sensors(latency=a.sensor_latency, **counts)
        except ValueError as e:
            raise UsageError(str(e)) from None
    elif a.sensor_noise is not None or a.sensor_latency:
        raise UsageError("--sensor-noise and --sensor-latency need --sensors device")
    plans = None
    if a.plans != "none":
        from airhockey import Plans

        if a.horizon < 1:
            raise UsageError("--horizon must be at least 1")
        plans = Plans(horizon=a.horizon, pairs=a.plans == "pairs")
    d = simulate_dataset(
        a.users,
        seed=a.seed,
        trials=(a.trials_min, a.trials_max),
        progress=lambda it: tqdm(it, desc="simulate", unit="step"),
        sensors=sensors,
        plans=plans,
    )
    save_npz(d, a.out)
    trials = len(set(zip(d.user, d.episode, strict=True)))
    print(f"wrote {a.out}: {len(d)} timesteps, {len(d.users)} users, {trials} trials")
    if a.plot:
        from research.figures import plot_population

        for p in plot_population(d, a.plot):
            print(f"wrote {p}")


def _add_import_csv(sub) -> None:
    s = sub.add_parser("import-csv", help="convert recorded logs (CSV) to the dataset format")
    s.add_argument("file")
    s.add_argument("--out", required=True)
    s.set_defaults(run=_import_csv)


def _import_csv(a):
    from research.data import import_csv, save_npz

    d = import_csv(a.file)
    save_npz(d, a.out)
    print(f"wrote {a.out}: {len(d)} timesteps, {len(d.users)} users, dims {d.dims}")


def _add_sim_report(sub) -> None:
    s = sub.add_parser("sim-report", help="predictability and individual differences of a dataset")
    s.add_argument("--data", required=True)
    s.add_argument("--json", help="also write the numbers as JSON")
    s.add_argument(
        "--hidden-intent",
        action="store_true",
        help="simulate the dataset again from its seed and also fit with the users' hidden intent",
    )
    s.set_defaults(run=_sim_report)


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


def _add_train(sub) -> None:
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


def _add_assess(sub) -> None:
    s = sub.add_parser("assess", help="adapted vs population vs zero-velocity MSE of a checkpoint on a dataset")
    s.add_argument("--checkpoint", required=True)
    s.add_argument("--data", required=True)
    s.add_argument("--repeats", type=int, default=5, help="support/query draws per user")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--threads", type=int, default=2)
    s.add_argument("--record", action="store_true", help="write the summary into the checkpoint's JSON")
    s.add_argument(
        "--without-recent",
        action="store_true",
        help="a window model as a client that sends no recent rows gets it: each query window is its row repeated",
    )
    s.add_argument("--out", type=Path, help="also write the adapted MSE, mean and per person, to this JSON file")
    s.set_defaults(run=_assess)


def _assess(a):
    import torch

    from models import checkpoint
    from research.assess import assess, markdown, summary, without_recent

    torch.set_num_threads(a.threads)
    if a.without_recent:
        if a.record:
            raise UsageError("--record keeps the protocol's numbers: leave out --without-recent")
        r = without_recent(a.checkpoint, a.data, repeats=a.repeats, seed=a.seed)
        for u in r["per_user"]:
            print(f"| {u['user']} | {u['adapted_mse']:.3e} |")
        print(f"adapted MSE without recent rows, mean over {len(r['per_user'])} users: {r['adapted_mse']:.3e}")
    else:
        r = assess(a.checkpoint, a.data, repeats=a.repeats, seed=a.seed)
        print(markdown(r))
    if a.out:
        per_user = {str(u["user"]): u["adapted_mse"] for u in r["per_user"]}
        doc = {"checkpoint": a.checkpoint, "data": a.data, "repeats": a.repeats, "seed": a.seed}
        doc |= {"without_recent": a.without_recent, "adapted_mse": r["adapted_mse"], "per_user": per_user}
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(doc, indent=1) + "\n")
    if a.without_recent:
        return
    if a.record:
        checkpoint.update_info(a.checkpoint, evaluation=summary(r, a.data, a.repeats, a.seed))
        print(f"recorded in {a.checkpoint}.json")


def _add_export(sub) -> None:
    s = sub.add_parser("export", help="save a checkpoint as a method evaluated from its training (e.g. reptile_bias)")
    s.add_argument("--checkpoint", required=True)
    s.add_argument("--method", required=True, help="a method whose checkpoint_of is the checkpoint's method")
    s.add_argument("--out", required=True)
    s.set_defaults(run=_export)


def _export(a):
    from research.export import export

    try:
        version = export(a.checkpoint, a.method, a.out)
    except ValueError as e:
        raise UsageError(str(e)) from None
    print(f"wrote {a.out} (model version {version})")


def _add_evaluate(sub) -> None:
    s = sub.add_parser("evaluate", help="cross-validated comparison of methods (the paper's Table I)")
    s.add_argument("--data", required=True)
    s.add_argument(
        "--methods",
        default="all",
        help="'all' (the paper's rows, ours with the window, the oracle), 'window' (every row with the "
        "window, ratios paired with ours_window), 'served' (the candidates for the served "
        "model, paired with ours_window) or comma-separated names",
    )
    s.add_argument("--config", choices=["cpu", "paper", "test"], default="cpu", help="preset protocol")
    s.add_argument("--folds", type=int)
    s.add_argument("--steps", type=int, help="meta-updates per model")
    s.add_argument("--seeds", type=int)
    s.add_argument("--repeats", type=int, help="support/query draws per test user")
    s.add_argument("--jobs", type=int, help="cells trained in parallel (one torch thread each)")
    s.add_argument("--device", help="torch device for training and evaluation: cpu (default) or cuda")
    s.add_argument("--analysis", action="store_true", help="also the data-needs sweep and the embedding analysis")
    s.add_argument(
        "--paired-with", help="the row every ratio is paired with (default: ours; ours_window with --methods window)"
    )
    s.add_argument("--out", required=True)
    _executor_flags(s)
    s.set_defaults(run=_evaluate)


def _evaluate(a):
    from dataclasses import replace

    from research.evaluation import PRESETS, evaluate
    from research.methods import SERVED, TABLE_I, TABLE_I_WINDOW

    proto = PRESETS[a.config]
    for k in ("folds", "steps", "seeds", "repeats", "jobs", "device"):
        if getattr(a, k) is not None:
            proto = replace(proto, **{k: getattr(a, k)})
    named = {"all": TABLE_I, "window": TABLE_I_WINDOW, "served": SERVED}
    methods = list(named.get(a.methods) or a.methods.split(","))
    rows = dict.fromkeys([*TABLE_I, *TABLE_I_WINDOW, *SERVED])
    unknown = sorted(set(methods) - set(rows))
    if unknown:
        raise UsageError(f"unknown methods {unknown}; choose from {list(rows)}")
    reference = a.paired_with or ("ours_window" if a.methods in ("window", "served") else "ours")
    if a.paired_with and reference not in methods:  # without it, a run without ours has no ratios
        raise UsageError(f"--paired-with {reference}: not among the methods evaluated")
    result = evaluate(
        a.data, a.out, methods, proto, executor=a.executor, address=a.address, retries=a.retries, reference=reference
    )
    print((Path(a.out) / "table.md").read_text())
    if a.analysis:
        from research.analysis import data_needs, embedding_analysis

        print(data_needs(a.data, a.out, proto))
        print(embedding_analysis(a.data, a.out, proto))
    return _failures(result)


def _failures(result: dict) -> int:
    """Exit status 1 when a cell failed after its retries (each named above with its error)."""
    if result["failed"]:
        print(f"{len(result['failed'])} cells failed: {', '.join(result['failed'])}", file=sys.stderr)
        return 1
    return 0


def _executor_flags(s) -> None:
    s.add_argument("--executor", choices=["local", "ray"], default="local", help="a local process pool, or Ray")
    s.add_argument("--address", help="with --executor ray: an existing cluster (host:port, ray://..., auto)")
    s.add_argument("--retries", type=int, default=2, help="tries after a cell's first failure, before reporting it")


def _add_curves(sub) -> None:
    s = sub.add_parser("curves", help="learning curves: MSE on unseen people against meta-updates (resumable)")
    s.add_argument("--data", required=True, help="the training population")
    s.add_argument("--eval-data", required=True, help="the people to evaluate on (another population)")
    s.add_argument(
        "--methods",
        default="all",
        help="'all' (the main rows of Table I and fine-tuning), 'window' (those rows with the window) "
        "or comma-separated",
    )
    s.add_argument("--budgets", default="1000,2000,5000,10000,20000", help="meta-updates at which to evaluate")
    s.add_argument("--train-users", default="", help="comma-separated ids (default 0-16)")
    s.add_argument("--repeats", type=int, default=5, help="support/query draws per person")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--jobs", type=int, default=2, help="training runs in parallel (one torch thread each)")
    s.add_argument("--out", required=True)
    _executor_flags(s)
    s.set_defaults(run=_curves)


def _curves(a):
    from research import curves

    methods = list({"all": curves.METHODS, "window": curves.WINDOW}.get(a.methods) or a.methods.split(","))
    unknown = sorted(set(methods) - set(curves.METHODS) - set(curves.EXTRA))
    if unknown:
        raise UsageError(f"unknown methods {unknown}; choose from {[*curves.METHODS, *curves.EXTRA]}")
    budgets = tuple(int(b) for b in a.budgets.split(","))
    users = [int(u) for u in a.train_users.split(",")] if a.train_users else list(range(17))
    result = curves.learning_curves(
        a.data,
        a.eval_data,
        a.out,
        methods,
        budgets,
        users,
        a.repeats,
        a.seed,
        a.jobs,
        executor=a.executor,
        address=a.address,
        retries=a.retries,
    )
    print(curves.markdown(result))
    curves.plot(result, Path(a.out) / "learning_curves.png")
    return _failures(result)


def _add_results(sub) -> None:
    s = sub.add_parser("results", help="regenerate docs/RESULTS.md's tables and figures from the committed outputs")
    s.add_argument("--check", action="store_true", help="only report blocks that differ (exit 1), write nothing")
    s.set_defaults(run=_results)


def _results(a):
    from research.results import regenerate

    changed = regenerate(write=not a.check)
    if a.check and changed:
        print(f"docs/RESULTS.md differs from the committed run outputs in: {', '.join(changed)}", file=sys.stderr)
        return 1
    print(f"regenerated {', '.join(changed)}" if changed else "docs/RESULTS.md matches the committed run outputs")
    return 0


def _add_drift(sub) -> None:
    s = sub.add_parser("drift", help="what live quality sees of simulated people who tire or switch (RESULTS §10)")
    s.add_argument("--checkpoint", default=None, help="checkpoint stem (default: the window model streams get)")
    s.add_argument("--users", type=int, default=20)
    s.add_argument("--seed", type=int, default=21)
    s.add_argument("--out", required=True, help="a JSON file of every person's numbers")
    s.add_argument("--summarize", action="store_true", help="only replay the tests over --out's batches again")
    s.set_defaults(run=_drift)


def _drift(a):
    import torch

    from models.files import SHIPPED_WINDOW
    from research.drift import markdown, run, summarized

    torch.set_num_threads(1)
    if a.summarize:
        doc = summarized(json.loads(Path(a.out).read_text()))
    else:
        doc = run(a.checkpoint or SHIPPED_WINDOW, a.users, a.seed)
    Path(a.out).write_text(json.dumps(doc, separators=(",", ":")) + "\n")  # every batch's sums: kept compact
    print(markdown(doc))


def _add_calibrate(sub) -> None:
    s = sub.add_parser("calibrate", help="a checkpoint's 90 %% region on people it was not trained on (RESULTS §14)")
    s.add_argument("--checkpoint", required=True, help="checkpoint stem")
    s.add_argument("--data", required=True, help="people the checkpoint was not trained on (data contract .npz)")
    s.add_argument("--level", type=float, default=0.9)
    s.add_argument("--record", action="store_true", help="write it into the checkpoint's JSON (its version stays)")
    s.set_defaults(run=_calibrate)


def _calibrate(a):
    import torch

    from models.checkpoint import update_info
    from research.data import load_npz
    from research.online import calibrate

    torch.set_num_threads(1)
    if not 0 < a.level < 1:
        raise UsageError("--level is a coverage between 0 and 1")
    doc = calibrate(a.checkpoint, load_npz(a.data), level=a.level)
    if a.record:
        update_info(a.checkpoint, calibration=doc)
    print(json.dumps(doc, indent=1))


def _add_online(sub) -> None:
    s = sub.add_parser("online", help="replay people's streams through online adaptation and regions (RESULTS §14)")
    s.add_argument("--checkpoint", default=None, help="checkpoint stem (default: the window model streams get)")
    s.add_argument("--data", help="people to replay (data contract .npz: simulated or imported)")
    s.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="disjoint draws of each person's trials")
    s.add_argument("--choose", action="store_true", help="replay every candidate setting (on training people)")
    s.add_argument("--drift", action="store_true", help="the people of `fastadapt drift` instead of --data")
    s.add_argument("--out", required=True, help="a JSON file of every person's numbers")
    s.set_defaults(run=_online)


def _online(a):
    import torch

    from models.files import SHIPPED_WINDOW
    from research import online

    torch.set_num_threads(1)
    checkpoint = a.checkpoint or SHIPPED_WINDOW
    if a.drift:
        doc = online.drift(checkpoint)
    else:
        from research.data import load_npz

        if not a.data:
            raise UsageError("--data names the people to replay (or --drift)")
        data = load_npz(a.data)
        if a.choose:
            doc = online.choose(checkpoint, data, a.seeds, log=lambda m: print(m, flush=True))
        else:
            doc = online.replay(checkpoint, data, a.seeds)
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(doc, separators=(",", ":")) + "\n")
    print(online.markdown(doc))


def _add_horizon(sub) -> None:
    s = sub.add_parser("horizon", help="train and evaluate the forecasters over a horizon (RESULTS §13), resumable")
    s.add_argument("--data", required=True, help="training people, simulated with --plans segments")
    s.add_argument("--test", required=True, help="unseen people, --plans segments")
    s.add_argument("--pairs", required=True, help="the same unseen people, --plans pairs")
    s.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    s.add_argument("--steps", type=int, default=3000, help="rollout-tuning updates a model")
    s.add_argument("--direct-steps", type=int, default=5000)
    s.add_argument("--runs", required=True, help="folder of the trained models")
    s.add_argument("--cells", required=True, help="folder of the per-seed cells (committed)")
    s.set_defaults(run=_horizon)


def _horizon(a):
    import torch

    from research.horizon.study import run

    torch.set_num_threads(1)
    for p in (a.data, a.test, a.pairs):
        if not Path(p).exists():
            raise UsageError(f"{p}: no such file")
    run(a.data, a.test, a.pairs, a.seeds, a.runs, a.cells, a.steps, a.direct_steps, log=lambda m: print(m, flush=True))


def _add_plan_forecaster(sub) -> None:
    s = sub.add_parser("plan-forecaster", help="train, calibrate and evaluate the plan forecaster (RESULTS §13)")
    s.add_argument("--data", required=True, help="training people, --plans segments")
    s.add_argument("--pairs", required=True, help="the same people, --plans pairs")
    s.add_argument("--calibration", required=True, help="people of their own, --plans segments (the regions)")
    s.add_argument("--test", required=True, help="unseen people, --plans segments")
    s.add_argument("--test-pairs", required=True, help="the same unseen people, --plans pairs")
    s.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    s.add_argument("--steps", type=int, default=6000)
    s.add_argument("--weight-decay", type=float, default=0.0)
    s.add_argument("--contrast-weight", type=float, default=1.0)
    s.add_argument("--runs", required=True, help="folder of the trained forecasters")
    s.add_argument("--cells", help="folder of the per-seed cells (committed)")
    s.add_argument(
        "--choose",
        metavar="OUT",
        help="instead: choose the updates and weight decay on the --calibration "
        "people and their --calibration-pairs, writing OUT (committed)",
    )
    s.add_argument("--calibration-pairs", help="with --choose: the calibration people, --plans pairs")
    s.set_defaults(run=_plan_forecaster)


def _plan_forecaster(a):
    import torch

    from research.horizon.planned_study import choose, run

    torch.set_num_threads(1)
    for p in (a.data, a.pairs, a.calibration, a.test, a.test_pairs, a.calibration_pairs or a.data):
        if not Path(p).exists():
            raise UsageError(f"{p}: no such file")
    if a.choose:
        if not a.calibration_pairs:
            raise UsageError("--choose needs --calibration-pairs")
        return choose(
            a.data, a.pairs, a.calibration, a.calibration_pairs, a.runs, a.choose, log=lambda m: print(m, flush=True)
        )
    if not a.cells:
        raise UsageError("--cells is required (or --choose)")
    run(
        a.data,
        a.pairs,
        a.calibration,
        a.test,
        a.test_pairs,
        a.seeds,
        a.runs,
        a.cells,
        a.steps,
        log=lambda m: print(m, flush=True),
        weight_decay=a.weight_decay,
        contrast_weight=a.contrast_weight,
    )


def _add_demo(sub) -> None:
    s = sub.add_parser("demo", help="adapt an unseen simulated user on a running service and replay a trial")
    s.add_argument("--url", default="http://127.0.0.1:8000")
    s.add_argument("--seed", type=int, default=2026)
    s.add_argument("--steps", type=int, default=600, help="timesteps of the trial to replay")
    s.add_argument("--key", help="an operator key (default: $FASTADAPT_API_KEY, else the key file)")
    s.add_argument("--key-file", default="fastadapt.keys.json", help="the key file a first start wrote")
    s.set_defaults(run=_demo)


def _demo(a):
    from research.demo import api_key, run

    run(a.url, api_key(a.key, a.key_file), seed=a.seed, steps=a.steps)
