"""The client library: one definition of the calls, so the sync and the async client expose the
same methods with the same signatures, and both work against a real server."""

import asyncio
import inspect

import pytest

from clients.client import CALLS, AsyncClient, Client
from tests.service.data import support_of
from tests.service.live import live_server


def _public(cls) -> dict:
    return {n: m for n, m in inspect.getmembers(cls, inspect.isfunction) if not n.startswith("_")}


def test_the_sync_and_async_clients_expose_the_same_calls():
    sync, not_sync = _public(Client), _public(AsyncClient)
    assert set(sync) - {"close"} == set(not_sync) - {"aclose"}
    for name in CALLS:
        assert inspect.signature(sync[name]) == inspect.signature(not_sync[name]), name
        assert sync[name].__doc__ == not_sync[name].__doc__
        assert not inspect.iscoroutinefunction(sync[name]) and inspect.iscoroutinefunction(not_sync[name])


@pytest.mark.full
def test_every_call_of_both_clients_against_a_real_server(trained, small_dataset, tmp_path):
    s = support_of(small_dataset, 5)
    row = (s["state"][0], s["robot"][0], s["human"][0])
    with live_server(checkpoint=trained, database_url=f"sqlite:///{tmp_path / 'c.db'}") as (url, keys):

        def sync_calls():
            with Client(url, keys["operator"]) as c:
                stored = c.adapt("ann@cell.1", s["state"], s["robot"], s["human"], s["next_human"])
                return [stored["version"], c.predict("ann@cell.1", *row).embedding_version, c.user("ann@cell.1")]

        async def async_calls():
            async with AsyncClient(url, keys["operator"]) as c:
                stored = await c.adapt("bob@cell.1", s["state"], s["robot"], s["human"], s["next_human"])
                p = await c.predict("bob@cell.1", *row)
                batch = await c.predict_batch("bob@cell.1", s["state"][:3], s["robot"][:3], s["human"][:3])
                again = await c.readapt("bob@cell.1")
                seen = (await c.users())["total"], (await c.versions("bob@cell.1"))["total"]
                trail = [e["action"] for e in (await c.audit())["events"]]
                model = (await c.model())["model_version"]
                await c.delete("bob@cell.1")
                return stored, p, batch, again, seen, trail, model, await c.users()

        version, served, ann = sync_calls()
        stored, p, batch, again, seen, trail, model, after = asyncio.run(async_calls())
    assert version == served == ann["current_version"] == 1
    assert stored["version"] == p.embedding_version == 1 and len(batch.next_human) == 3
    assert again["version"] == 2 and seen == (2, 2) and model == p.model_version
    assert {"adapt", "readapt"} <= set(trail)
    assert [u["user_id"] for u in after["users"]] == ["ann@cell.1"]


def test_every_error_code_the_service_sends_has_its_client_exception():
    from clients import errors
    from service.http.errors import STATUS

    for error, status in STATUS.items():
        got = errors.error_for(status, {"error": error.code, "message": "m"})
        assert type(got) not in (errors.FastadaptError, errors.ServerError) or status >= 500, error.code
        assert got.status == status
