"""The service's subcommands: serve, openapi, asyncapi, keys, readapt. Each parser sits beside its
handler; a bad setting or argument ends the command with one line (a StartupError)."""

import getpass
import json
import os
import sys
from contextlib import contextmanager
from pathlib import Path

from service.start.prepare import StartupError, load_models, load_settings, open_store, preflight


def add_commands(sub) -> None:
    for add in (_add_serve, _add_documents, _add_readapt, _add_keys):
        add(sub)


def _given(**overrides) -> dict:
    return {k: v for k, v in overrides.items() if v is not None}


def _actor() -> str:
    return f"cli:{getpass.getuser()}"


def _add_serve(sub) -> None:
    s = sub.add_parser("serve", help="run the HTTP service (settings from FASTADAPT_* variables)")
    s.add_argument("--host")
    s.add_argument("--port", type=int)
    s.add_argument("--database-url")
    s.add_argument("--checkpoint")
    s.add_argument("--log-level", default="info")
    s.add_argument("--access-log", action="store_true", help="log every request (off by default: docs/OPERATIONS.md)")
    s.add_argument("--workers", type=int, default=1, help="server processes on the port (they share the store)")
    s.add_argument(
        "--plane",
        choices=["all", "predict", "control"],
        help="the routes served: the robots' (predict), registration and dashboards' (control), or all (default)",
    )
    s.set_defaults(run=_serve)


def _serve(a) -> None:
    import tempfile

    import uvicorn

    from service.app import create_app
    from service.domain.offload import SUPERVISOR

    overrides = _given(host=a.host, port=a.port, database_url=a.database_url, checkpoint=a.checkpoint)
    overrides |= _given(access_log=a.access_log or None, plane=a.plane)
    settings = load_settings(overrides)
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
    # Several processes on one port: each builds its app from the same FASTADAPT_* settings (and
    # checks them as this one does) and keeps its cache in step with the others through the store's
    # change feed; their metrics meet in prometheus-client's multiprocess directory.
    preflight(settings)
    os.environ.update({f"FASTADAPT_{k.upper()}": str(v) for k, v in overrides.items()})
    os.environ.setdefault("PROMETHEUS_MULTIPROC_DIR", tempfile.mkdtemp(prefix="fastadapt-metrics-"))
    os.environ[SUPERVISOR] = str(os.getpid())  # the workers end with this process, however it ends
    uvicorn.run("service.app:create_app", factory=True, workers=a.workers, **run)


def _add_documents(sub) -> None:
    for name, what in (("openapi", "the service's OpenAPI document"), ("asyncapi", "the stream's AsyncAPI document")):
        s = sub.add_parser(name, help=f"write {what} ('-': to stdout)")
        s.add_argument("--out", default=f"{name}.json")
        s.set_defaults(run=_document, document=name)


def _document(a) -> None:
    from service.app import build_app
    from service.http.asyncapi import asyncapi
    from service.settings import Settings

    settings = Settings.model_construct()
    contract = _contract(settings)
    spec = build_app(settings, contract).openapi() if a.document == "openapi" else asyncapi(contract)
    text = json.dumps(spec, indent=2) + "\n"
    if a.out == "-":
        sys.stdout.write(text)
    else:
        Path(a.out).write_text(text)
        print(f"wrote {a.out}")


def _contract(settings):
    """What the served models let a body hold, as a server with these settings documents it."""
    from service.http.inputs import InputContract

    return InputContract.of(load_models(settings), settings)


@contextmanager
def _write_sessions(database_url: str | None):
    """Write sessions on the store named by the settings, migrated to this code's schema; the
    engine's connections are closed when the command ends."""
    from service.store.db import session_factory

    engine = open_store(load_settings(_given(database_url=database_url)), pool_size=1)
    try:
        yield session_factory(engine, write=True)
    finally:
        engine.dispose()


def _add_readapt(sub) -> None:
    s = sub.add_parser("readapt", help="re-adapt every stored person to a checkpoint (resumable, runs beside servers)")
    s.add_argument("--checkpoint", required=True, help="the new checkpoint stem")
    s.add_argument("--database-url")
    s.add_argument("--threads", type=int, default=1, help="torch threads")
    s.set_defaults(run=_readapt)


def _readapt(a) -> int:
    import torch

    from service.domain.readapt import ProgressBar, readapt_all
    from service.values import Caller

    settings = load_settings(_given(database_url=a.database_url, checkpoint=a.checkpoint))
    torch.set_num_threads(a.threads)
    models = load_models(settings)
    model = models.model
    also = f" (or lacks window model {models.window.version}'s, registered with episodes)" if models.window else ""
    print(f"re-adapting everyone whose newest embedding is not of model {model.version}{also}", file=sys.stderr)
    with _write_sessions(a.database_url) as sessions:
        r = readapt_all(sessions, models, Caller(_actor(), "operator"), settings.keep_versions, ProgressBar("readapt"))
    print(f"re-adapted {len(r.done)} people to model {model.version}")
    for user, why in sorted(r.failed.items()):
        print(f"could not re-adapt {user}: {why}")
    if r.changed:
        print(f"{len(r.changed)} people changed while this ran ({', '.join(r.changed[:10])}…): run it again")
    return 1 if r.failed else 0


def _add_keys(sub) -> None:
    from service.store.keys import ROLES

    s = sub.add_parser("keys", help="API keys: create, list, revoke (on the store of FASTADAPT_DATABASE_URL)")
    s.add_argument("--database-url")
    ks = s.add_subparsers(dest="keys_command", required=True)
    k = ks.add_parser("create", help="make a key and print it once")
    k.add_argument("--role", required=True, choices=list(ROLES))
    k.add_argument("--name", required=True)
    k.add_argument("--supplies", default="", help=SUPPLIES_HELP)
    ks.add_parser("list", help="names, roles, whom they supply and dates (never the keys)")
    k = ks.add_parser("supplies", help="replace whose live rows a key may supply as a stored support")
    k.add_argument("name")
    k.add_argument("patterns", help=SUPPLIES_HELP + " ('' for nobody)")
    k = ks.add_parser("revoke", help="revoke a key by name (every server stops accepting it)")
    k.add_argument("name")
    s.set_defaults(run=_keys)


SUPPLIES_HELP = "comma-separated ids and prefix* cells whose streamed rows may become their stored support"


def _keys(a) -> None:
    from service.store import queries

    with _write_sessions(a.database_url) as sessions, sessions() as session:
        if a.keys_command == "create":
            try:
                key = queries.create_key(session, a.name, a.role, _actor(), a.supplies)
            except ValueError as e:
                raise StartupError(str(e)) from None
            print(key)
            print(f"made key {a.name!r} (role {a.role}); it is shown once: store it now", file=sys.stderr)
        elif a.keys_command == "list":
            print("| name | role | supplies | created | revoked |\n|---|---|---|---|---|")
            for k in queries.list_keys(session):
                revoked = k.revoked_at.isoformat(timespec="seconds") if k.revoked_at else ""
                made = k.created_at.isoformat(timespec="seconds")
                print(f"| {k.name} | {k.role} | {k.supplies if k.role != 'operator' else '*'} | {made} | {revoked} |")
        elif a.keys_command == "supplies":
            try:
                changed = queries.set_supplies(session, a.name, a.patterns, _actor())
            except ValueError as e:
                raise StartupError(str(e)) from None
            if not changed:
                raise StartupError(f"no active key named {a.name!r}")
            print(f"key {a.name!r} supplies {a.patterns or 'nobody'}")
        elif not queries.revoke_key(session, a.name, _actor()):
            raise StartupError(f"no active key named {a.name!r}")
        else:
            print(f"revoked key {a.name!r}")
